# Inertial average optical flow w of eq 6: w = (v - v_deck) / h + noise (eqs 7, 23), world NED.
# Published by flow-estimator (or a flow-sensor adapter) once per camera frame pair.
uint8 STATUS_OK=0          # fit accepted
uint8 STATUS_DEGRADED=1    # fit accepted with few inliers or a large residual
uint8 STATUS_FAILED=2      # tracking failed: w is not valid, do not use

std_msgs/Header header               # stamp: exposure time of the newer frame; frame_id: world_ned
builtin_interfaces/Time stamp_prev   # exposure time of the older frame of the pair
geometry_msgs/Vector3 w              # (1/s) inertial average optical flow, world NED; w.z = -hdot/h
geometry_msgs/Vector3 w_body         # (1/s) the same flow before rotation into the world, body FRD
uint32 n_points                      # (count) inlier tracks used in the fit
uint32 n_tracked                     # (count) tracks attempted
float32 quality                      # (0..1) fraction of inliers, scaled down by the fit residual
float32 residual                     # (1/s) RMS residual of the inlier fit
uint8 status                         # STATUS_*
string source                        # oracle, vision, mavlink
