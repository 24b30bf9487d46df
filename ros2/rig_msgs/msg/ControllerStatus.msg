# Controller state, one per control step.
std_msgs/Header header                 # stamp: control step time; frame_id: world_ned
builtin_interfaces/Time input_stamp    # stamp of the flow sample this step used
string phase                           # idle, hover, landing, touchdown, failsafe, abort
string alarm                           # empty, or the reason for failsafe / a warning
geometry_msgs/Vector3 w_setpoint       # (1/s) desired flow w^d (0 in hover, (0, 0, omega*) in landing)
geometry_msgs/Vector3 w_measured       # (1/s) flow used in this step
geometry_msgs/Vector3 integral         # (1) integral of w of eq 8, per axis
geometry_msgs/Vector3 u                # (N) thrust vector command of eq 8 / eq 25
geometry_msgs/Vector3 position_estimate  # (m) relative position estimate xi~ of eq 34, world NED
float64 gamma                          # (1) h / h0 of eq 35
float64 kp                             # (N s) hover gain k_P of eq 8
float64 ki                             # (N) hover gain k_I of eq 8
float64 k                              # (1/s) landing gain k of eq 25
float64 omega_star                     # (1/s) landing set-point omega* of eq 25
float64 k_min                          # (1/s) lower bound of k from condition eq 26
float64 gain_margin                    # (1) k / k_min (condition eq 26 holds when > 1)
float64 flow_age                       # (s) step time minus input_stamp
float64 oscillation_metric             # (1) self-induced oscillation detector output (0 when off)
bool oscillation_detected
