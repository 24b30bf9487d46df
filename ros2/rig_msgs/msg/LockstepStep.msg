# Lockstep (runtime internal): the clock master lets a service act up to time_ns.
uint64 step             # step counter
int64 time_ns           # (nanoseconds) grant: the service runs every timer and delivery due at or before it
string[] services       # services that act in this step
Delivery[] deliveries   # messages to deliver, in order
bool stop               # finish: services exit after acknowledging
