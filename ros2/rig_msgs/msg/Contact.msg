# Landing-gear contact with the deck, published by vehicle-plant at first touch (and on lift-off).
std_msgs/Header header                 # stamp: contact time; frame_id: world_ned
bool in_contact
float64 height                         # (meters) h = z_G - z at contact (landing-gear height)
geometry_msgs/Vector3 relative_velocity  # (m/s) v - v_deck at contact, world NED (z > 0: descending)
