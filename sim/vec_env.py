"""Several task envs in one process behind one batched API, with auto-reset and episode statistics.

Each step's results travel as one numpy structured array (`StepRecords`, one record per env): the in-process
env builds it, worker processes send its raw bytes, and `split_records` turns it into the API's values.
"""

from dataclasses import dataclass

import numpy as np

from sim.config import EnvConfig, robot_spec
from sim.env import EnvStep, TaskEnv
from sim.tasks import TASK_TYPES


@dataclass
class Observation:
    """Batched observations of N envs."""

    image: np.ndarray | None
    """(N, H, W, 3) uint8 wrist-camera RGB, or None when image_size == 0."""
    proprio: np.ndarray
    """(N, P) float32: joint positions scaled to [-1, 1] by the limits, then 0.1 x joint velocities (P = 2J)."""
    state: np.ndarray
    """(N, S) float32 oracle state: proprio then the task state (see sim.tasks)."""
    joint_position: np.ndarray
    """(N, J) float64 radians (metres for prismatic joints), in `joint_names` order."""
    joint_velocity: np.ndarray
    """(N, J) float64."""


@dataclass(frozen=True)
class EnvLayout:
    """Sizes that fix the record layout and the API's attributes."""

    action_dim: int
    proprio_dim: int
    state_dim: int
    image_size: int
    max_episode_length: int
    joint_names: tuple[str, ...]

    @classmethod
    def of(cls, cfg: EnvConfig) -> "EnvLayout":
        spec = robot_spec(cfg.robot_name)
        task = TASK_TYPES[cfg.task_kind]
        return cls(
            spec.num_joints,
            2 * spec.num_joints,
            2 * spec.num_joints + task.state_dim(len(spec.fingertip_links)),
            cfg.image_size,
            task.max_episode_length,
            spec.joints,
        )

    def record_dtype(self) -> np.dtype:
        j = self.action_dim
        fields: list[tuple[str, str] | tuple[str, str, tuple[int, ...]]] = [
            ("proprio", "<f4", (self.proprio_dim,)),
            ("state", "<f4", (self.state_dim,)),
            ("joint_position", "<f8", (j,)),
            ("joint_velocity", "<f8", (j,)),
            ("reward", "<f4"),
            ("done", "?"),
            ("success", "?"),
            ("timeout", "?"),
            ("episode_return", "<f4"),
            ("episode_length", "<i4"),
            ("episode_success", "?"),
        ]
        if self.image_size:
            fields.insert(0, ("image", "u1", (self.image_size, self.image_size, 3)))
        return np.dtype(fields)


INFO_FIELDS = ("success", "timeout", "episode_return", "episode_length", "episode_success")


def split_records(records: np.ndarray) -> tuple[Observation, np.ndarray, np.ndarray, dict]:
    """(N,) records -> (Observation, reward (N,) float32, done (N,) bool, info dict of (N,) arrays)."""
    image = records["image"].copy() if "image" in (records.dtype.names or ()) else None
    obs = Observation(
        image,
        records["proprio"].copy(),
        records["state"].copy(),
        records["joint_position"].copy(),
        records["joint_velocity"].copy(),
    )
    # Fields beyond INFO_FIELDS that an env's records add (Meta-World's episode_last_success) join the info.
    extra = [k for k in records.dtype.names or () if k.startswith("episode_") and k not in INFO_FIELDS]
    info = {k: records[k].copy() for k in (*INFO_FIELDS, *extra)}
    return obs, records["reward"].copy(), records["done"].copy(), info


class VecEnvAttributes:
    """The attributes every vectorised env exposes (DESIGN.md)."""

    def _set_attributes(self, cfg: EnvConfig, layout: EnvLayout) -> None:
        self.cfg, self.layout = cfg, layout
        self.task = cfg.task
        self.num_envs = cfg.num_envs
        self.action_dim = layout.action_dim
        self.proprio_dim = layout.proprio_dim
        self.state_dim = layout.state_dim
        self.image_size = layout.image_size
        self.max_episode_length = layout.max_episode_length
        self.joint_names = layout.joint_names

    def check_actions(self, actions) -> np.ndarray:
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, self.action_dim):
            raise ValueError(
                f"{self.task}: actions must have shape (num_envs, action_dim) = "
                f"{(self.num_envs, self.action_dim)}, got {actions.shape}"
            )
        if not np.all(np.isfinite(actions)):
            raise ValueError(f"{self.task}: actions contain NaN or inf")
        return actions

    def check_active(self, active) -> np.ndarray | None:
        """None (every env steps) or an (N,) bool mask of the envs that step."""
        if active is None:
            return None
        mask = np.asarray(active)
        if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
            raise ValueError(
                f"{self.task}: active must be a ({self.num_envs},) bool mask, got {mask.dtype} {mask.shape}"
            )
        return mask


class InProcessVecEnv(VecEnvAttributes):
    """A vectorised env whose envs (`self.envs`, each with a close()) step in this process: reset and step come
    from its reset_records and step_records."""

    envs: list

    def reset_records(self, seed: int | None = None) -> np.ndarray:
        raise NotImplementedError

    def step_records(self, actions: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        raise NotImplementedError

    def reset(self, seed: int | None = None) -> Observation:
        """The first observations; with `seed`, env i is re-seeded with seed + i first (as EnvConfig.seed)."""
        return split_records(self.reset_records(seed))[0]

    def step(self, actions, active=None) -> tuple[Observation, np.ndarray, np.ndarray, dict]:
        """One step of every env, or with `active` ((N,) bool) of those envs only: the others are neither
        simulated nor rendered and keep their state for a later step; their rows are zeros, done False (an
        evaluation whose envs finished their episodes stops paying for them)."""
        return split_records(self.step_records(self.check_actions(actions), self.check_active(active)))

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.envs = []


class LocalVecEnv(InProcessVecEnv):
    """Envs first_index .. first_index + cfg.num_envs - 1 of a configuration, stepped in this process."""

    def __init__(self, cfg: EnvConfig, first_index: int = 0):
        self._set_attributes(cfg, EnvLayout.of(cfg))
        spec = robot_spec(cfg.robot_name)
        self.envs = [
            TaskEnv(cfg.task_kind, spec, cfg.image_size, cfg.seed + first_index + i, cfg.end_on_success)
            for i in range(cfg.num_envs)
        ]
        self.first_index = first_index
        self.records = np.zeros(cfg.num_envs, self.layout.record_dtype())
        self.episode_return = np.zeros(cfg.num_envs, np.float64)

    def reset_records(self, seed: int | None = None) -> np.ndarray:
        """Resets every env; with `seed`, env i first gets a new generator seeded with seed + i (its index in
        the whole configuration), so that the same seed gives the same episodes again."""
        self.records[...] = 0
        for i, env in enumerate(self.envs):
            if seed is not None:
                env.seed(seed + self.first_index + i)
            self._write_observation(i, env.reset())
        self.episode_return[:] = 0
        return self.records

    def step_records(self, actions: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        self.records[...] = 0
        for i, env in enumerate(self.envs):
            if active is not None and not active[i]:
                continue
            out = env.step(actions[i])
            self.episode_return[i] += out.reward
            r = self.records[i]
            r["reward"], r["success"] = out.reward, out.success
            r["done"] = out.terminated or out.truncated
            if r["done"]:
                r["timeout"] = out.truncated
                r["episode_return"] = self.episode_return[i]
                r["episode_length"] = env.step_count
                r["episode_success"] = out.success
                self.episode_return[i] = 0
                out = env.reset()
            self._write_observation(i, out)
        return self.records

    def _write_observation(self, i: int, out: EnvStep) -> None:
        r = self.records[i]
        if out.image is not None:
            r["image"] = out.image
        r["proprio"], r["state"] = out.proprio, out.state
        r["joint_position"], r["joint_velocity"] = out.joint_position, out.joint_velocity
