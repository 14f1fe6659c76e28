# A whole sweep's signal along the spine: values[i] at grid point (start_index + i) * spacing_m
# (patient y; negative caudal of the S1 tip), published when the sweep ends. phase: zero_phase (forward-backward filters, no lag)
# or causal (the live filters). values normalised to [0, 1] over the sweep; raw before that;
# x_m, z_m: the probe tip in the patient frame at each grid point.
std_msgs/Header header
string signal
string phase
int32 start_index
float64 spacing_m
float64[] values
float64[] raw
float64[] x_m
float64[] z_m
