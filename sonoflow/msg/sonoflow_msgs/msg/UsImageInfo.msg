# Geometry of the B-mode image published beside it (as camera_info is to an image).
# Rows are axial samples, columns scanlines; spacings are of that beam-space grid.
std_msgs/Header header
string geometry
float64 axial_spacing_m
float64 lateral_spacing_m
float64 depth_m
float64 aperture_m
float64 centre_frequency_hz
float64 steer_half_angle_deg
