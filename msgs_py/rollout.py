"""numpy <-> RolloutChunk: what an actor collected for the learner, T steps x N envs.

The observation dict (by key, as learner/actor_critic.py names them) travels as one float32 block whose
columns are split by obs_keys / obs_dims.
"""
from dataclasses import dataclass

import numpy as np
from std_msgs.msg import Header

from msgs_py.fields import float32_field, read_array
from precontrol_interfaces.msg import RolloutChunk

PER_STEP_FIELDS = ("log_probs", "values", "rewards", "dones", "timeouts")
EPISODE_FIELDS = ("episode_returns", "episode_lengths", "episode_successes")


@dataclass
class Rollout:
    """One RolloutChunk as arrays; T steps, N envs, A action dims; float32 throughout."""

    actor_id: str
    policy_version: int
    first_sequence: int
    obs: dict[str, np.ndarray]
    """by key, (T, N, dim)"""
    actions: np.ndarray
    """(T, N, A)"""
    log_probs: np.ndarray
    """(T, N)"""
    values: np.ndarray
    """(T, N)"""
    rewards: np.ndarray
    """(T, N)"""
    dones: np.ndarray
    """(T, N) 1.0 where the step ended the episode"""
    timeouts: np.ndarray
    """(T, N) 1.0 where that end was a truncation"""
    last_obs: dict[str, np.ndarray]
    """by key, (N, dim): the observation after the last step"""
    last_values: np.ndarray
    """(N,)"""
    episode_returns: np.ndarray
    """(E,) episodes that ended inside the chunk"""
    episode_lengths: np.ndarray
    """(E,)"""
    episode_successes: np.ndarray
    """(E,) 1.0 or 0.0"""


def rollout_msg(rollout: Rollout, header: Header | None = None) -> RolloutChunk:
    num_steps, num_envs, action_dim = rollout.actions.shape
    keys = list(rollout.obs)
    if list(rollout.last_obs) != keys:
        raise ValueError(f"rollout last_obs keys {list(rollout.last_obs)} differ from obs keys {keys}")
    for key in keys:
        if rollout.obs[key].shape[:2] != (num_steps, num_envs) or rollout.obs[key].ndim != 3:
            raise ValueError(f"rollout obs[{key!r}] has shape {rollout.obs[key].shape}, "
                             f"expected ({num_steps}, {num_envs}, dim)")
        if rollout.last_obs[key].shape != rollout.obs[key].shape[1:]:
            raise ValueError(f"rollout last_obs[{key!r}] has shape {rollout.last_obs[key].shape}, "
                             f"expected {rollout.obs[key].shape[1:]}")
    for name in PER_STEP_FIELDS:
        if getattr(rollout, name).shape != (num_steps, num_envs):
            raise ValueError(f"rollout {name} has shape {getattr(rollout, name).shape}, "
                             f"expected ({num_steps}, {num_envs})")
    if rollout.last_values.shape != (num_envs,):
        raise ValueError(f"rollout last_values has shape {rollout.last_values.shape}, expected ({num_envs},)")
    episode_count = rollout.episode_returns.shape
    if any(getattr(rollout, name).shape != episode_count for name in EPISODE_FIELDS):
        raise ValueError("rollout episode_returns, episode_lengths and episode_successes differ in length")
    msg = RolloutChunk(actor_id=rollout.actor_id, policy_version=rollout.policy_version,
                       first_sequence=rollout.first_sequence, num_steps=num_steps, num_envs=num_envs,
                       action_dim=action_dim, obs_keys=keys,
                       obs_dims=[int(rollout.obs[key].shape[2]) for key in keys])
    if header is not None:
        msg.header = header
    msg.obs = float32_field(np.concatenate([rollout.obs[key] for key in keys], axis=2))
    msg.last_obs = float32_field(np.concatenate([rollout.last_obs[key] for key in keys], axis=1))
    for name in ("actions", "last_values", *PER_STEP_FIELDS, *EPISODE_FIELDS):
        setattr(msg, name, float32_field(getattr(rollout, name)))
    return msg


def _split_columns(block: np.ndarray, keys: list[str], dims: list[int]) -> dict[str, np.ndarray]:
    bounds = np.cumsum([0, *dims])
    return {key: block[..., bounds[i]:bounds[i + 1]] for i, key in enumerate(keys)}


def read_rollout(msg: RolloutChunk) -> Rollout:
    t, n = msg.num_steps, msg.num_envs
    keys, dims = list(msg.obs_keys), [int(d) for d in msg.obs_dims]
    if len(keys) != len(dims):
        raise ValueError(f"RolloutChunk has {len(keys)} obs_keys but {len(dims)} obs_dims")
    width = sum(dims)
    episode_count = len(msg.episode_returns)
    return Rollout(
        actor_id=msg.actor_id, policy_version=msg.policy_version, first_sequence=msg.first_sequence,
        obs=_split_columns(read_array(msg.obs, np.float32, (t, n, width), "RolloutChunk obs"), keys, dims),
        actions=read_array(msg.actions, np.float32, (t, n, msg.action_dim), "RolloutChunk actions"),
        **{name: read_array(getattr(msg, name), np.float32, (t, n), f"RolloutChunk {name}")
           for name in PER_STEP_FIELDS},
        last_obs=_split_columns(read_array(msg.last_obs, np.float32, (n, width), "RolloutChunk last_obs"),
                                keys, dims),
        last_values=read_array(msg.last_values, np.float32, (n,), "RolloutChunk last_values"),
        **{name: read_array(getattr(msg, name), np.float32, (episode_count,), f"RolloutChunk {name}")
           for name in EPISODE_FIELDS})
