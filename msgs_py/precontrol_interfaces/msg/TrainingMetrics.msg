# Named figures from one node at one point of training (names namespaced: losses/value, charts/fps, ...).

std_msgs/Header header
string source                # the node that measured them
uint64 step                  # environment steps consumed by the learner so far
uint64 version               # the policy version these figures belong to
string[] names
float64[] values             # same length as names
