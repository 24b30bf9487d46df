# Lifecycle events and alarms (phase changes, touchdown, restarts, warnings).
uint8 DEBUG=10
uint8 INFO=20
uint8 WARN=30
uint8 ERROR=40

std_msgs/Header header   # stamp: time of the event
string source            # service name
uint8 level              # DEBUG, INFO, WARN, ERROR
string code              # machine-readable, dotted: phase.landing, touchdown, service.restarted, ...
string text              # human-readable
KeyValue[] data          # structured details
