# Ground truth under the probe: whether a vertebra is in view, and which level (S1, L5..L1).
std_msgs/Header header
bool present
string level
