int32 sec        # (seconds)
uint32 nanosec   # (nanoseconds) 0..999999999
