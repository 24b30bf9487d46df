# Lockstep (runtime internal): deliver one buffered message to a service at a sim time.
string target       # service that receives it
string topic
string src          # publishing node
uint64 seq          # publisher sequence number on that topic
int64 due_ns        # (nanoseconds) sim time of delivery
