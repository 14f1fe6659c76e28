# A sink's running summary of what it received.
std_msgs/Header header
uint64 frames
uint64 samples
float64 signal_mean
float64 signal_std
float64 image_mean
