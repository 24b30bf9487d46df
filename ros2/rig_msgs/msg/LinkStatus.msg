# Shaping applied to one topic (for one subscriber, or all when subscriber is "*").
string topic
string subscriber
float64 latency_ms      # (milliseconds) added delay
float64 jitter_ms       # (milliseconds) uniform jitter half-width, delay clipped at 0
float64 drop            # (0..1) drop probability
float64 rate_hz         # (Hz) rate limit, 0 = none
string rate_mode        # decimate or hold (sample-and-hold)
uint64 delivered        # (count) messages delivered
uint64 dropped          # (count) messages dropped by the drop probability
uint64 limited          # (count) messages removed by the rate limit
