"""A tiny numpy task implementing the sim vec-env API, for PPO tests that must learn in seconds.

PointReach: a point in the unit square moves by 0.1 * action per step towards a random goal; reward is
minus the distance; success once the point stays within 0.1 of the goal for 5 consecutive steps; episodes
last 40 steps (then time out). A random policy rarely succeeds; a good one does nearly always.
"""

from dataclasses import dataclass

import numpy as np


@dataclass
class ToyObservation:
    image: None
    proprio: np.ndarray
    state: np.ndarray


class PointReachVecEnv:
    action_dim = 2
    proprio_dim = 2
    state_dim = 4
    image_size = 0
    max_episode_length = 40
    task = "PointReach"

    def __init__(self, num_envs: int, seed: int):
        self.num_envs = num_envs
        self.rng = np.random.default_rng(seed)
        self.position = np.zeros((num_envs, 2))
        self.goal = np.zeros((num_envs, 2))
        self.length = np.zeros(num_envs, dtype=int)
        self.episode_return = np.zeros(num_envs)
        self.streak = np.zeros(num_envs, dtype=int)
        self.succeeded = np.zeros(num_envs, dtype=bool)

    def _reset_envs(self, mask: np.ndarray) -> None:
        n = int(mask.sum())
        self.position[mask] = self.rng.uniform(-1, 1, (n, 2))
        self.goal[mask] = self.rng.uniform(-1, 1, (n, 2))
        self.length[mask] = 0
        self.episode_return[mask] = 0
        self.streak[mask] = 0
        self.succeeded[mask] = False

    def _observation(self) -> ToyObservation:
        return ToyObservation(
            image=None,
            proprio=self.position.astype(np.float32),
            state=np.concatenate([self.position, self.goal], axis=1).astype(np.float32),
        )

    def reset(self) -> ToyObservation:
        self._reset_envs(np.ones(self.num_envs, dtype=bool))
        return self._observation()

    def step(self, actions: np.ndarray, active: np.ndarray | None = None):
        """As the vec env API: with `active`, the other envs hold their state and report done False."""
        if actions.shape != (self.num_envs, self.action_dim):
            raise ValueError(f"actions must be {(self.num_envs, self.action_dim)}, got {actions.shape}")
        moving = np.ones(self.num_envs, dtype=bool) if active is None else active
        step = np.where(moving[:, None], 0.1 * np.clip(actions, -1, 1), 0.0)
        self.position = np.clip(self.position + step, -1, 1)
        distance = np.linalg.norm(self.position - self.goal, axis=1)
        reward = np.where(moving, -distance, 0.0).astype(np.float32)
        self.streak = np.where(moving, np.where(distance < 0.1, self.streak + 1, 0), self.streak)
        self.succeeded |= self.streak >= 5
        self.length += moving
        self.episode_return += reward
        done = (self.length >= self.max_episode_length) & moving
        info = {
            "success": self.succeeded.copy(),
            "timeout": done.copy(),
            "episode_return": self.episode_return.copy(),
            "episode_length": self.length.copy(),
            "episode_success": self.succeeded.copy(),
        }
        self._reset_envs(done)
        return self._observation(), reward, done, info

    def close(self) -> None:
        pass


def make_toy_env(task: str, num_envs: int, image_size: int, seed: int, num_workers: int) -> PointReachVecEnv:
    """The trainer's make_env signature; only the toy task exists here."""
    if task != "PointReach" or image_size != 0:
        raise ValueError(f"the toy env is PointReach without images, got task {task!r}, image_size {image_size}")
    return PointReachVecEnv(num_envs, seed)
