"""Policy evaluation on a vectorised environment: success rate, return and length over finished episodes.

The policy is any function from a batched Observation to (N, A) actions, so the same evaluation serves
precontrol's deterministic ActorCritic and other libraries' policies (bench/ppo_vs_sb3.py).
"""
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class EvalResult:
    """Figures over the evaluated episodes."""

    num_episodes: int
    """Episodes counted."""
    success_rate: float
    """Fraction of episodes that succeeded (10 consecutive steps at the goal condition)."""
    mean_return: float
    """Mean undiscounted episode return."""
    mean_length: float
    """Mean episode length in env steps."""
    env_steps: int
    """Env steps the evaluation took (all envs)."""


def evaluate(env, policy: Callable[[object], np.ndarray], num_episodes: int) -> EvalResult:
    """Run `policy` on `env` (reset first) until each env has finished ceil(num_episodes / N) episodes.

    Counting a fixed number of episodes per env, rather than the first episodes to finish, keeps short
    (early-reset) episodes from being over-represented.
    """
    if num_episodes <= 0:
        raise ValueError(f"num_episodes must be positive, got {num_episodes}")
    quota = math.ceil(num_episodes / env.num_envs)
    finished = np.zeros(env.num_envs, dtype=int)
    successes, returns, lengths = [], [], []
    obs = env.reset()
    env_steps = 0
    while (finished < quota).any():
        obs, _reward, done, info = env.step(np.clip(policy(obs), -1.0, 1.0).astype(np.float32))
        env_steps += env.num_envs
        for i in np.flatnonzero(done & (finished < quota)):
            successes.append(bool(info["episode_success"][i]))
            returns.append(float(info["episode_return"][i]))
            lengths.append(float(info["episode_length"][i]))
            finished[i] += 1
    return EvalResult(num_episodes=len(successes), success_rate=float(np.mean(successes)),
                      mean_return=float(np.mean(returns)), mean_length=float(np.mean(lengths)), env_steps=env_steps)
