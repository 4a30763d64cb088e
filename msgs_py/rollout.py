"""numpy <-> RolloutChunk: what an actor collected for the learner, T steps x N envs.

The observation dict (by key, as learner/rl/actor_critic.py names them) travels as one float32 block whose
columns are split by obs_keys / obs_dims; an observation of several dimensions per sample (patch tokens, (L, D))
travels flattened, obs_dims holding L x D, and the receiver that knows its shape gets it back shaped.
"""

import numpy as np
from precontrol_interfaces.msg import RolloutChunk
from std_msgs.msg import Header

from learner.rl.chunk import Rollout
from msgs_py.fields import check_dim, float32_field, read_array

PER_STEP_FIELDS = ("log_probs", "values", "rewards", "dones", "timeouts")
EPISODE_FIELDS = ("episode_returns", "episode_lengths", "episode_successes")


def columns(shape: tuple[int, ...]) -> int:
    """The columns an observation of per-sample `shape` takes in the message's obs block."""
    return int(np.prod(shape))


def rollout_msg(rollout: Rollout, header: Header | None = None) -> RolloutChunk:
    num_steps, num_envs, action_dim = rollout.actions.shape
    keys = list(rollout.obs)
    if list(rollout.last_obs) != keys:
        raise ValueError(f"rollout last_obs keys {list(rollout.last_obs)} differ from obs keys {keys}")
    for key in keys:
        if rollout.obs[key].shape[:2] != (num_steps, num_envs) or rollout.obs[key].ndim < 3:
            raise ValueError(
                f"rollout obs[{key!r}] has shape {rollout.obs[key].shape}, expected ({num_steps}, {num_envs}, ...)"
            )
        if rollout.last_obs[key].shape != rollout.obs[key].shape[1:]:
            raise ValueError(
                f"rollout last_obs[{key!r}] has shape {rollout.last_obs[key].shape}, "
                f"expected {rollout.obs[key].shape[1:]}"
            )
    for name in PER_STEP_FIELDS:
        if getattr(rollout, name).shape != (num_steps, num_envs):
            raise ValueError(
                f"rollout {name} has shape {getattr(rollout, name).shape}, expected ({num_steps}, {num_envs})"
            )
    if rollout.last_values.shape != (num_envs,):
        raise ValueError(f"rollout last_values has shape {rollout.last_values.shape}, expected ({num_envs},)")
    episode_count = rollout.episode_returns.shape
    if any(getattr(rollout, name).shape != episode_count for name in EPISODE_FIELDS):
        raise ValueError("rollout episode_returns, episode_lengths and episode_successes differ in length")
    dims = [columns(rollout.obs[key].shape[2:]) for key in keys]
    msg = RolloutChunk(
        actor_id=rollout.actor_id,
        policy_version=rollout.policy_version,
        first_sequence=rollout.first_sequence,
        num_steps=num_steps,
        num_envs=num_envs,
        action_dim=action_dim,
        obs_keys=keys,
        obs_dims=dims,
    )
    if header is not None:
        msg.header = header
    flat = [rollout.obs[key].reshape(num_steps, num_envs, dim) for key, dim in zip(keys, dims, strict=True)]
    msg.obs = float32_field(np.concatenate(flat, axis=2))
    last = [rollout.last_obs[key].reshape(num_envs, dim) for key, dim in zip(keys, dims, strict=True)]
    msg.last_obs = float32_field(np.concatenate(last, axis=1))
    for name in ("actions", "last_values", *PER_STEP_FIELDS, *EPISODE_FIELDS):
        setattr(msg, name, float32_field(getattr(rollout, name)))
    return msg


def _split_columns(
    block: np.ndarray, keys: list[str], dims: list[int], shapes: dict[str, tuple[int, ...]] | None
) -> dict[str, np.ndarray]:
    """block (..., sum(dims)) -> by key (..., *shape), shape = shapes[key] or (dim,)."""
    bounds = np.cumsum([0, *dims])
    lead = block.shape[:-1]
    return {
        key: block[..., bounds[i] : bounds[i + 1]].reshape(*lead, *(shapes[key] if shapes else (dims[i],)))
        for i, key in enumerate(keys)
    }


def read_rollout(
    msg: RolloutChunk, obs_shapes: dict[str, tuple[int, ...]] | None = None, action_dim: int | None = None
) -> Rollout:
    """RolloutChunk -> Rollout (read-only views); ValueError naming the field when a size does not fit, a value is
    not finite or out of bounds (fields.MAX_MAGNITUDE), the chunk is empty, or its observation keys and sizes or
    its action size differ from the ones given (the learner's policy: ActorCriticSpec.obs_shapes, each key's
    per-sample shape, which the observations come back in; None accepts any, each (T, N, dim))."""
    t, n = msg.num_steps, msg.num_envs
    if t == 0 or n == 0:
        raise ValueError(f"RolloutChunk has {t} steps of {n} envs")
    keys, dims = list(msg.obs_keys), [int(d) for d in msg.obs_dims]
    if len(keys) != len(dims):
        raise ValueError(f"RolloutChunk has {len(keys)} obs_keys but {len(dims)} obs_dims")
    if obs_shapes is not None:
        expected = {key: columns(shape) for key, shape in obs_shapes.items()}
        if dict(zip(keys, dims, strict=True)) != expected:
            raise ValueError(f"RolloutChunk observations {dict(zip(keys, dims, strict=True))}, expected {expected}")
    check_dim("RolloutChunk action_dim", msg.action_dim, action_dim)
    width = sum(dims)
    episode_count = len(msg.episode_returns)

    def read(name: str, shape: tuple[int, ...]) -> np.ndarray:
        return read_array(getattr(msg, name), np.float32, shape, f"RolloutChunk {name}", bounded=True)

    return Rollout(
        actor_id=msg.actor_id,
        policy_version=msg.policy_version,
        first_sequence=msg.first_sequence,
        obs=_split_columns(read("obs", (t, n, width)), keys, dims, obs_shapes),
        actions=read("actions", (t, n, msg.action_dim)),
        **{name: read(name, (t, n)) for name in PER_STEP_FIELDS},
        last_obs=_split_columns(read("last_obs", (n, width)), keys, dims, obs_shapes),
        last_values=read("last_values", (n,)),
        **{name: read(name, (episode_count,)) for name in EPISODE_FIELDS},
    )
