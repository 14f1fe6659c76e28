# One scalar sample of a signal, stamped with the time of the data it derives from.
std_msgs/Header header
float64 value
