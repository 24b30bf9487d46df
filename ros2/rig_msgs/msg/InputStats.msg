# Input validation counters of one service, cumulative since the process started (a restarted
# service counts from 0 again). Published by every service with subscriptions at
# validation.stats_rate_hz on rig/diagnostics; see docs/reliability.md for the reasons.
std_msgs/Header header   # stamp: the service's clock when the counters were read
string service           # the service counting
TopicInput[] topics      # one per subscribed topic that received anything
