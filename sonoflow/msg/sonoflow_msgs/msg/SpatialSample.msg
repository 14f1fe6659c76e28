# One sample of a signal resampled along the spine (seed ch. 6.2.5-6.2.6): its value where the probe's
# progress along the spine (patient y) crossed grid point index * spacing_m, interpolated between the
# time samples around it. header.stamp: the sample at or past the grid point; frame_id: patient.
# value: normalised live (running min/max so far, [0, 1]); raw: before that normalisation.
std_msgs/Header header
string signal
int32 index
float64 spacing_m
float64 position_m
geometry_msgs/Point point
float64 value
float64 raw
