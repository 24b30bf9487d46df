"""vehicle-plant: the simulated VTOL (eqs 1-5), its disturbance Delta, IMU and deck contact."""
