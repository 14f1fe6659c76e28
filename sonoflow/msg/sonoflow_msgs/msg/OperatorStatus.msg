# What an operator tells about its input that it could not use: state (ok, skipped, no_answer),
# what was wrong and where (detail), and how many inputs it has skipped so far.
std_msgs/Header header
string state
string detail
uint64 skipped
