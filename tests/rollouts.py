"""Random rollout chunks of a given shape, for the tests (and benchmarks) that send or convert them."""

import numpy as np

from learner.rl.chunk import Rollout


def random_rollout(
    rng: np.random.Generator,
    steps: int,
    envs: int,
    obs_dims: dict[str, int | tuple[int, ...]],
    action_dim: int,
    episodes: int = 1,
    policy_version: int = 1,
    first_sequence: int = 0,
    actor_id: str = "actor0",
) -> Rollout:
    """A chunk of `steps` x `envs` with standard-normal observations (by key, of the given widths or per-sample
    shapes), actions,
    log-probs, values and rewards, about one done in five, no timeouts, and `episodes` finished episodes."""

    def f32(*shape: int) -> np.ndarray:
        return rng.standard_normal(shape).astype(np.float32)

    shapes = {key: dim if isinstance(dim, tuple) else (dim,) for key, dim in obs_dims.items()}
    return Rollout(
        actor_id=actor_id,
        policy_version=policy_version,
        first_sequence=first_sequence,
        obs={key: f32(steps, envs, *shape) for key, shape in shapes.items()},
        actions=f32(steps, envs, action_dim),
        log_probs=f32(steps, envs),
        values=f32(steps, envs),
        rewards=f32(steps, envs),
        dones=(rng.random((steps, envs)) < 0.2).astype(np.float32),
        timeouts=np.zeros((steps, envs), np.float32),
        last_obs={key: f32(envs, *shape) for key, shape in shapes.items()},
        last_values=f32(envs),
        episode_returns=f32(episodes),
        episode_lengths=f32(episodes),
        episode_successes=np.ones(episodes, np.float32),
    )
