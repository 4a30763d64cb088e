# The actor's actions for all the envs of one sim node, answering the EnvStep with the same sequence.

std_msgs/Header header       # stamp: when the actor sent it
uint64 sequence              # the EnvStep these actions answer
uint64 policy_version        # the PolicyWeights version that chose them
uint32 num_envs
uint32 action_dim
float32[] actions            # (num_envs, action_dim) row-major, in [-1, 1]
