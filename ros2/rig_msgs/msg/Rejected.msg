# A payload the recorder could not write into its topic's typed channel (it does not decode with the
# topic's schema, or its topic is not in the table), kept raw in rig/rejected so that nothing is lost.
std_msgs/Header header   # stamp: publication time in the runtime header (the arrival time without one)
string topic             # key expression it was published on
string type              # the topic's message type ("" for a topic not in the table)
string publisher         # publishing node named in the runtime header ("" without a header)
uint64 seq               # its sequence number in the runtime header (0 without a header)
string reason            # why it was refused: decode (not a CDR message of the type), size (bytes left
                         # over after the message), unknown-topic
string detail            # the decoder's message
uint8[] data             # the payload as received
