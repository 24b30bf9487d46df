# Thrust vector command u of eq 5 and the set-point the vehicle's inner loop tracks.
std_msgs/Header header                 # stamp: time the command was computed; frame_id: world_ned
builtin_interfaces/Time input_stamp    # stamp of the flow sample this command used
geometry_msgs/Vector3 u                # (N) thrust vector u = T_d R_d e3, world NED (eq 5)
float64 thrust                         # (N) thrust magnitude T_d = |u|, after limits
geometry_msgs/Quaternion attitude      # desired attitude R_d, body FRD -> world NED, yaw held
float64 yaw                            # (radians) desired yaw
