# Where the probe tip should be (patient frame) and how hard it should press along its axis.
# force_n > 0: the probe axis is force controlled (the target's axial component is ignored);
# force_n == 0: a pure pose command.
std_msgs/Header header
geometry_msgs/Pose target
float64 force_n
