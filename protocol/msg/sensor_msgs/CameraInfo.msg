std_msgs/Header header      # stamp: exposure time; frame_id: camera_optical
uint32 height               # (pixels)
uint32 width                # (pixels)
string distortion_model     # plumb_bob
float64[] d                 # distortion coefficients
float64[9] k                # intrinsic matrix, row-major (fx 0 cx; 0 fy cy; 0 0 1), pixels
float64[9] r                # rectification matrix
float64[12] p               # projection matrix
uint32 binning_x
uint32 binning_y
sensor_msgs/RegionOfInterest roi
