# Ground truth of a simulated subject as JSON (vertebra and gap positions along the spine).
std_msgs/Header header
string json
