# Operator command to the rig (from the ground station or `rig cmd`).
std_msgs/Header header     # stamp: time sent
uint32 id                  # request id, echoed in CommandResult
string source              # who sent it
string command             # hover, land, abort, resume, set, link
string[] args              # KEY=VALUE arguments
