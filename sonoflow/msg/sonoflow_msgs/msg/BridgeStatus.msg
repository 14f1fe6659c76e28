# A bridge's link to its device or peer. state: connecting, connected, stalled, disconnected, failed.
# received counts the messages taken from the device since the operator started; idle_s is the time
# since the last one (receive clock).
std_msgs/Header header
string state
string peer
string detail
uint64 received
float64 idle_s
