Pose pose
float64[36] covariance  # row-major 6x6 (x, y, z, rot x, rot y, rot z)
