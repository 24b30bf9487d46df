# Bounds of the deck motion that the landing gain condition (eq 26) needs.
std_msgs/Header header                 # frame_id: world_ned
float64 max_vertical_acceleration      # (m/s^2) |z_G''|max implied by the motion model
float64 max_vertical_velocity          # (m/s) |z_G'|max
float64 max_vertical_displacement      # (meters) max |z_G - z_G0|
