# The robot's safety state: mode (idle, track, hold, retract), contact, and why it refused or held.
std_msgs/Header header
string mode
bool in_contact
string event
string reason
