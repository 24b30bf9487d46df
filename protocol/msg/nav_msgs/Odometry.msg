# Pose of child_frame_id in header.frame_id; twist: linear velocity in header.frame_id (rig convention,
# world NED), angular velocity in child_frame_id (body FRD).
std_msgs/Header header
string child_frame_id
geometry_msgs/PoseWithCovariance pose
geometry_msgs/TwistWithCovariance twist
