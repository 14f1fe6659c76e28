# Vertebral levels along the spine (seed ch. 6.2.7-6.3.2), live (final false) or at the end of the sweep.
# method: cpd or tcn; signals: image, force or fusion; source: the signals it read (causal or zero_phase).
# classes[i]: index into class_names at grid point (start_index + i) * spacing_m along the spine.
# Per counted level (caudal to cranial): levels[j], its vertebra's position along the spine
# position_m[j] (Kalman-filtered live, with position_std_m[j]; NaN std when not tracked), where it
# is counted (start_m[j], end_m[j]), and the vertebra's point in the patient frame (probe tip above it).
# current_level: the class at the probe (probe_position_m, the newest grid point): a level or a gap
# such as "L4-L5" (the CPD counts levels only); empty before any.
std_msgs/Header header
bool final
string method
string signals
string source
string current_level
float64 probe_position_m
int32 start_index
float64 spacing_m
string[] class_names
uint8[] classes
string[] levels
float64[] position_m
float64[] position_std_m
float64[] start_m
float64[] end_m
geometry_msgs/Point[] points
