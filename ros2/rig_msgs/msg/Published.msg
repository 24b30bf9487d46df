# Lockstep (runtime internal): one message published during a step.
string topic
uint64 seq
int64 stamp_ns      # (nanoseconds) sim time of publication
