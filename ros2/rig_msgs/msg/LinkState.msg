# All link shaping in force, published at start, on change and at 1 Hz.
std_msgs/Header header
string owner             # who applies it: the lockstep master or a service (real time)
LinkStatus[] links
