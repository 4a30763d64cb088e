# num_steps consecutive steps of all the envs one actor drives, for the learner. Every array is float32,
# flattened row-major with shape (num_steps, num_envs, ...) as noted. The actor swaps weights only between
# chunks, so one policy version produced the whole chunk.

std_msgs/Header header       # stamp: when the chunk was completed
string actor_id
uint64 policy_version        # the PolicyWeights version that acted
uint64 first_sequence        # sequence of the EnvStep of the chunk's first step
uint32 num_steps
uint32 num_envs
uint32 feature_dim           # embedding dim (pixels) or oracle state dim
uint32 proprio_dim           # 0 when the policy sees no proprio
uint32 action_dim

float32[] features           # (num_steps, num_envs, feature_dim) observation the policy saw
float32[] proprio            # (num_steps, num_envs, proprio_dim)
float32[] actions            # (num_steps, num_envs, action_dim)
float32[] log_probs          # (num_steps, num_envs) of the actions under policy_version
float32[] values             # (num_steps, num_envs) value estimates under policy_version
float32[] rewards            # (num_steps, num_envs) reward of each action
float32[] dones              # (num_steps, num_envs) 1 where the action ended the episode
float32[] timeouts           # (num_steps, num_envs) 1 where that end was a truncation

# The observation after the last step, for bootstrapping.
float32[] last_features      # (num_envs, feature_dim)
float32[] last_proprio       # (num_envs, proprio_dim)
float32[] last_values        # (num_envs,)

# Episodes that ended inside the chunk, one entry each.
float32[] episode_returns
float32[] episode_lengths
float32[] episode_successes  # 1 or 0
