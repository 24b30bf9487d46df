# Lockstep (runtime internal): a service finished a step.
uint64 step
string service
int64 next_timer_ns     # (nanoseconds) next timer due, -1 = none
Published[] published   # what it published during the step, in order
string[] subscriptions  # first acknowledgement only: subscribed keys, suffix "!" = reacts at once
string[] publications   # first acknowledgement only: keys the service publishes
bool request_stop       # the service asks to end the run (scenario complete)
string stop_reason
