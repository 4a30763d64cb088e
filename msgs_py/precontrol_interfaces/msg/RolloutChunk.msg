# num_steps consecutive steps of all the envs one actor drives, for the learner. Every array is float32,
# flattened row-major with shape (num_steps, num_envs, ...) as noted. The actor swaps weights only between
# chunks, so one policy version produced the whole chunk. Time-step convention: learner/rollout.py.

std_msgs/Header header       # stamp: when the chunk was completed
string actor_id
uint64 policy_version        # the PolicyWeights version that acted
uint64 first_sequence        # sequence of the EnvStep of the chunk's first step
uint32 num_steps
uint32 num_envs
uint32 action_dim

# The policy observation by key (e.g. "state", or "embedding" and "proprio"): key i takes obs_dims[i]
# consecutive columns of obs.
string[] obs_keys
uint32[] obs_dims
float32[] obs                # (num_steps, num_envs, sum(obs_dims)) the observation each action was chosen on
float32[] actions            # (num_steps, num_envs, action_dim)
float32[] log_probs          # (num_steps, num_envs) of the actions under policy_version
float32[] values             # (num_steps, num_envs) value estimates under policy_version
float32[] rewards            # (num_steps, num_envs) reward of each action
float32[] dones              # (num_steps, num_envs) 1 where the action ended the episode
float32[] timeouts           # (num_steps, num_envs) 1 where that end was a truncation

# The observation after the last step, for bootstrapping.
float32[] last_obs           # (num_envs, sum(obs_dims))
float32[] last_values        # (num_envs,) its value under policy_version

# Episodes that ended inside the chunk, one entry each.
float32[] episode_returns
float32[] episode_lengths
float32[] episode_successes  # 1 or 0
