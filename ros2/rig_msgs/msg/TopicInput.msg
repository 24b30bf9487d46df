# What one service did with the messages of one subscribed topic.
string topic
uint64 received          # (count) payloads that reached the service (after link shaping)
uint64 delivered         # (count) passed validation and given to the service's callback
uint64 rejected          # (count) refused, all reasons together
RejectCount[] reasons    # refused, per reason (decode, duplicate, non-finite, out-of-range, ...)
