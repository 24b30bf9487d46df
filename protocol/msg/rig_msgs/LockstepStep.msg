# Lockstep (runtime internal): the clock master lets services act up to time_ns.
uint64 step             # step counter
int64 time_ns           # (nanoseconds) sim time of this step
string[] services       # services that act in this step
Delivery[] deliveries   # messages to deliver, in order
bool stop               # finish: services exit after acknowledging
