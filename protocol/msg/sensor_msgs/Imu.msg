# Body-frame IMU sample (frame_id body_frd). Covariance element 0 = -1 means "not provided".
std_msgs/Header header
geometry_msgs/Quaternion orientation        # attitude body FRD -> world NED (from the attitude estimator)
float64[9] orientation_covariance           # row-major 3x3
geometry_msgs/Vector3 angular_velocity      # (rad/s) gyro, body FRD
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration   # (m/s^2) specific force, body FRD (reads -g e3_b at rest)
float64[9] linear_acceleration_covariance
