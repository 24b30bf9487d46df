# Time since the rig's epoch: sim time in lockstep (starts at 0), Unix time in real time.
int32 sec        # (seconds)
uint32 nanosec   # (nanoseconds) 0..999999999
