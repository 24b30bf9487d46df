# Answer to a GroundCommand.
std_msgs/Header header
uint32 id              # id of the GroundCommand answered
string source          # service answering
bool accepted
string message         # what was done, or why the command was refused
