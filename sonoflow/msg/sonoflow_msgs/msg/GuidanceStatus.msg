# The injection-guidance planner's state, published every tick (operators/guidance): its stage
# (sweep, count, return, servo, lift_left, transit_left, contact_left, sagittal_left, ... retract,
# done or failed), the target, why the guidance failed (reason; empty while it has not), the
# servo's newest errors (NaN before any update) and, in the last message, the guidance report as JSON.
std_msgs/Header header
string stage
string target
string reason
float64 lateral_error_m
float64 along_error_m
string json
