std_msgs/Header header  # stamp: exposure time; frame_id: camera_optical
uint32 height           # (pixels)
uint32 width            # (pixels)
string encoding         # mono8
uint8 is_bigendian
uint32 step             # (bytes) row length
uint8[] data            # row-major pixels, size step * height
