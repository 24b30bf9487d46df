# Tracked points of one camera frame pair and their image displacement, for display (the ground
# station draws them on the image). Published by flow-estimator (vision) once per frame pair, with
# the stamp of the rig/flow sample the pair produced. Arrays have one entry per track.
std_msgs/Header header   # stamp: exposure time of the newer frame; frame_id: camera_optical
float32[] x              # (pixels) track position in the newer frame, x right
float32[] y              # (pixels) track position in the newer frame, y down
float32[] dx             # (pixels) displacement from the older frame (newer - older), as tracked (not derotated)
float32[] dy             # (pixels) displacement from the older frame, y down
uint8[] inlier           # 1 = inlier of the flow fit, 0 = outlier or lost track
