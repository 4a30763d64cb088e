"""An actor's rollout chunk (`Rollout`) and its assembly step by step (`ChunkAssembler`): the actor node records
each action when it takes it and the outcome (reward, done, timeout) when the next EnvStep reports it.
msgs_py/rollout.py carries a Rollout as a RolloutChunk message.

Time-step convention as learner/rl/rollout.py: index t holds o_t, a_t, log pi(a_t|o_t), V(o_t), then r_t and
done_t from the EnvStep that followed a_t.
"""

from dataclasses import dataclass

import numpy as np


@dataclass
class Rollout:
    """One RolloutChunk as arrays; T steps, N envs, A action dims; float32 throughout."""

    actor_id: str
    policy_version: int
    first_sequence: int
    obs: dict[str, np.ndarray]
    """by key, (T, N, *shape): (T, N, dim) for vectors, (T, N, L, D) for patch tokens"""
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
    """by key, (N, *shape): the observation after the last step"""
    last_values: np.ndarray
    """(N,)"""
    episode_returns: np.ndarray
    """(E,) episodes that ended inside the chunk"""
    episode_lengths: np.ndarray
    """(E,)"""
    episode_successes: np.ndarray
    """(E,) 1.0 or 0.0"""


class ChunkAssembler:
    def __init__(self, horizon: int, num_envs: int, obs_shapes: dict[str, tuple[int, ...]], action_dim: int):
        """obs_shapes: each observation's per-sample shape by key (ActorCriticSpec.obs_shapes)."""
        self.horizon, self.num_envs = horizon, num_envs
        self.obs = {key: np.zeros((horizon, num_envs, *shape), np.float32) for key, shape in obs_shapes.items()}
        self.actions = np.zeros((horizon, num_envs, action_dim), np.float32)
        self.per_step = {
            name: np.zeros((horizon, num_envs), np.float32)
            for name in ("log_probs", "values", "rewards", "dones", "timeouts")
        }
        self.reset()

    def reset(self) -> None:
        """Forget the chunk in progress."""
        self.steps = 0
        """Steps whose outcome is recorded."""
        self.awaiting_outcome = False
        """An action was taken at index `steps` and its outcome has not arrived yet."""
        self.first_sequence = 0
        self.version = 0
        self.episodes: list[tuple[float, float, float]] = []

    @property
    def empty(self) -> bool:
        return self.steps == 0 and not self.awaiting_outcome

    @property
    def full(self) -> bool:
        return self.steps == self.horizon

    def add_action(
        self,
        sequence: int,
        version: int,
        obs: dict[str, np.ndarray],
        actions: np.ndarray,
        log_probs: np.ndarray,
        values: np.ndarray,
    ) -> None:
        """The action taken at EnvStep `sequence` under policy `version`: obs by key (N, *shape), actions (N, A)."""
        if self.awaiting_outcome or self.full:
            raise RuntimeError("ChunkAssembler.add_action: the previous step is not complete or the chunk is full")
        if self.empty:
            self.first_sequence, self.version = sequence, version
        elif version != self.version:
            raise RuntimeError(f"chunk started under version {self.version}, action under {version}")
        t = self.steps
        for key, value in obs.items():
            self.obs[key][t] = value
        self.actions[t] = actions
        self.per_step["log_probs"][t] = log_probs
        self.per_step["values"][t] = values
        self.awaiting_outcome = True

    def add_outcome(
        self,
        reward: np.ndarray,
        done: np.ndarray,
        timeout: np.ndarray,
        episode_return: np.ndarray,
        episode_length: np.ndarray,
        episode_success: np.ndarray,
    ) -> None:
        """The EnvStep after the action: (N,) arrays; the episode figures count where done."""
        if not self.awaiting_outcome:
            raise RuntimeError("ChunkAssembler.add_outcome without an action")
        t = self.steps
        self.per_step["rewards"][t] = reward
        self.per_step["dones"][t] = done
        self.per_step["timeouts"][t] = timeout
        for i in np.flatnonzero(done):
            self.episodes.append((float(episode_return[i]), float(episode_length[i]), float(episode_success[i])))
        self.steps += 1
        self.awaiting_outcome = False

    def rollout(self, actor_id: str, last_obs: dict[str, np.ndarray], last_values: np.ndarray) -> Rollout:
        """The full chunk with the observation after its last step (N, *shape) and that observation's value (N,)."""
        if not self.full:
            raise RuntimeError(f"chunk has {self.steps} of {self.horizon} steps")
        episodes = np.asarray(self.episodes, np.float32).reshape(-1, 3)
        return Rollout(
            actor_id=actor_id,
            policy_version=self.version,
            first_sequence=self.first_sequence,
            obs=self.obs,
            actions=self.actions,
            **self.per_step,
            last_obs={key: np.asarray(value, np.float32) for key, value in last_obs.items()},
            last_values=np.asarray(last_values, np.float32),
            episode_returns=episodes[:, 0].copy(),
            episode_lengths=episodes[:, 1].copy(),
            episode_successes=episodes[:, 2].copy(),
        )
