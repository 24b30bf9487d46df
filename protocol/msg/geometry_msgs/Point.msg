float64 x  # (meters)
float64 y  # (meters)
float64 z  # (meters)
