# What an operator of a signal chain could not use and why: severity warning or error, a short
# code (nan_input, no_pose, irregular_rate, too_short, no_levels, ...) and the detail.
std_msgs/Header header
string severity
string code
string detail
