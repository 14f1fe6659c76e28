# The level count of a sweep scored against the subject's ground truth, as JSON (each level's
# estimated and true position in mm, error, IoU, correct; the fraction of levels correct), or the
# reason there is no answer. Published once, when the sweep ends.
std_msgs/Header header
bool answered
float64 fraction_correct
string json
