# A force and a torque (the rig's wind gust: a force in the frame of the stamped message, world NED).
Vector3 force   # (N)
Vector3 torque  # (N m)
