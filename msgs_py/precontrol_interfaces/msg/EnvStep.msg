# One step of all the envs of one sim node: what the actor needs besides the image embeddings.
# Arrays are indexed by env (length num_envs); vectors per env are flattened row-major (num_envs, dim).
# The camera images of the same step go out as an ImageBatch with the same sequence.

std_msgs/Header header       # stamp: sim time of the step; frame_id: the sim node's name
uint64 sequence              # step counter of this sim node; actions answer it with the same number
uint32 num_envs

float32[] reward             # (num_envs,) reward of the action that led here; 0 on the first step
bool[] done                  # (num_envs,) the episode ended with that action (the env was reset since)
bool[] timeout               # (num_envs,) the end was a truncation by episode length (bootstrap the value)
bool[] success               # (num_envs,) the episode's success so far

uint32 proprio_dim
float32[] proprio            # (num_envs, proprio_dim) scaled joint positions and velocities
uint32 state_dim
float32[] state              # (num_envs, state_dim) oracle state; empty when the sim does not send it

# Figures of the episodes that ended here, valid where done is true.
float32[] episode_return     # (num_envs,)
uint32[] episode_length      # (num_envs,)
bool[] episode_success       # (num_envs,)
