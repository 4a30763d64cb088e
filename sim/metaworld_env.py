"""Meta-World v3 tasks (`metaworld/<task>`, e.g. metaworld/drawer-open-v3) behind sim's vectorised-env API.

`MetaWorldVecEnv` has `LocalVecEnv`'s API and attributes (reset(seed) -> Observation; step(actions) ->
(Observation, reward, done, info) with auto-reset; reset_records/step_records for sim.worker), so
sim.make_vec_env, the worker processes, learner.rl.evaluate.evaluate, the benchmark's closed-loop evaluation and
bag.record_demos run Meta-World unchanged. Per env:

- Task: Meta-World's goal-observable class of the task, as CortexBench builds it: object and goal positions
  drawn anew at every reset (`_freeze_rand_vec` off), from the env's own generator (`seeded_rand_vec`), which
  `seed + i` seeds, so the same seed gives the same episodes (and first frames) again.
- Episode: EPISODE_LENGTH steps (CortexBench's 500, Meta-World's own max_path_length); with
  EnvConfig.end_on_success it ends (as a truncation, like sim's tasks) at the first step whose success flag is
  set.
- Success: Meta-World's info["success"]. An episode succeeded if the flag was set at ANY step (the Meta-World
  maintainers' definition: episodes do not end on success): info["success"] is that latched flag so far and
  info["episode_success"] its value when the episode ends. CortexBench and R3M count the flag at the LAST step:
  that figure is info["episode_last_success"] (with end_on_success the two are equal by construction).
- Image: the (image_size, image_size, 3) uint8 RGB of the named camera CAMERA (see there), rendered off-screen
  by `mujoco.Renderer` on EGL, with the shadow, reflection and skybox flags off (the objects stay visible; a
  quarter of the default flags' cost on a software renderer).
- proprio and joint_position: Meta-World's first 4 observation dims, hand x, y, z (metres) and the gripper's
  opening (JOINT_NAMES), as CortexBench's proprioception; joint_velocity: their change since the previous step
  over the control period (zero after a reset); state: the full observation vector (39 dims: hand, gripper,
  objects, previous frame's copy, goal).
- Actions: (4,) in [-1, 1]: hand displacement x, y, z (scaled by Meta-World's action_scale) and gripper effort.

`make_expert(env)` gives Meta-World's own scripted policy (metaworld.policies) for an in-process env.

MUJOCO_GL is set to egl here, before mujoco loads (unless the caller set it), as the only place that does.
"""

import atexit
import os
import warnings
import weakref
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402  (MUJOCO_GL must be set before mujoco loads)
import numpy as np  # noqa: E402
from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE  # noqa: E402
from metaworld.policies import ENV_POLICY_MAP  # noqa: E402

from sim.config import METAWORLD_PREFIX, EnvConfig  # noqa: E402
from sim.vec_env import EnvLayout, InProcessVecEnv, Observation  # noqa: E402

EPISODE_LENGTH = 500
"""Control steps per episode (CortexBench; Meta-World's max_path_length)."""
CAMERA = "corner4"
"""The image's camera. CortexBench renders R3M's `top_cap2`, which exists only in R3M's Meta-World fork; of v3's
cameras (topview, corner, corner2, corner3, corner4, behindGripper, gripperPOV) corner4 is taken as the nearest:
an elevated view from in front of the table, turned upright, that shows the gripper, the objects and the goal;
topview looks straight down (the arm hides what the gripper holds), corner2 has corner4's direction from twice
as far (the objects get a quarter of the pixels) and corner/corner3 look from the side."""
JOINT_NAMES = ("hand_x", "hand_y", "hand_z", "gripper")
"""The 4 proprioceptive values (Meta-World's first observation dims), as joint_states names them."""
STATE_DIM = 39
"""Meta-World v3's observation vector."""
ACTION_DIM = 4
TASK_NAMES = tuple(name for name in ENV_POLICY_MAP if f"{name}-goal-observable" in ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE)
"""Meta-World task names that have both an env and a scripted policy (metaworld/<name>)."""

_RENDERERS: "weakref.WeakSet[mujoco.Renderer]" = weakref.WeakSet()


def _close_renderers() -> None:
    """Frees every still-open renderer's EGL context at exit: freed later, by the renderer's __del__ once
    mujoco.egl's module globals are gone, Mesa's EGL prints an AttributeError."""
    for renderer in list(_RENDERERS):
        renderer.close()


def _track(renderer: mujoco.Renderer) -> None:
    """Registers `renderer` for _close_renderers, which goes to atexit after the first renderer exists, i.e.
    after mujoco.egl (which that renderer imports) registered its own eglTerminate: atexit runs the later
    registration first, so the contexts are freed while the display is still up."""
    if not _RENDERERS:
        atexit.unregister(_close_renderers)
        atexit.register(_close_renderers)
    _RENDERERS.add(renderer)


def check_task(task: str) -> str:
    """The Meta-World name of a `metaworld/<name>` task; a clear error for an unknown one."""
    name = task.removeprefix(METAWORLD_PREFIX)
    if not task.startswith(METAWORLD_PREFIX) or name not in TASK_NAMES:
        raise ValueError(
            f"unknown Meta-World task {task!r}; expected {METAWORLD_PREFIX}<name>, name one of {list(TASK_NAMES)}"
        )
    return name


def layout(cfg: EnvConfig) -> EnvLayout:
    return EnvLayout(ACTION_DIM, len(JOINT_NAMES), STATE_DIM, cfg.image_size, EPISODE_LENGTH, JOINT_NAMES)


def record_dtype(env_layout: EnvLayout) -> np.dtype:
    """sim's step-record layout plus the last step's success flag (info["episode_last_success"])."""
    return np.dtype(env_layout.record_dtype().descr + [("episode_last_success", "?")])


@dataclass
class _Episode:
    steps: int = 0
    ret: float = 0.0
    success: bool = False


class MetaWorldEnv:
    """One Meta-World task env, seeded, with its renderer."""

    def __init__(self, name: str, image_size: int, seed: int, camera: str = CAMERA):
        # The goal-observable classes' own __init__ takes the seed (metaworld.env_dict); the stubs show the base's.
        self.env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{name}-goal-observable"](seed=seed)  # type: ignore[call-arg]
        # Goal-observable envs freeze the positions drawn at construction; CortexBench draws new ones per episode.
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.env.max_path_length = EPISODE_LENGTH
        self.seed(seed)
        self.dt = float(self.env.dt)
        self.renderer = None
        if image_size:
            if mujoco.mj_name2id(self.env.model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
                raise ValueError(f"{name}: no camera {camera!r}")
            self.camera = camera
            # v3's corner cameras are defined upside down (their image-up axis points below the horizon): turning
            # their image by 180 degrees is the same camera rolled upright (flipping rows alone would mirror it).
            up = self.env.data.cam(camera).xmat.reshape(3, 3)[:, 1]
            self.upright = bool(up[2] >= 0)
            self.renderer = mujoco.Renderer(self.env.model, image_size, image_size)
            _track(self.renderer)
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                self.renderer.scene.flags[flag] = False
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        self.obs = np.zeros(STATE_DIM)
        self.previous = np.zeros(len(JOINT_NAMES))

    def seed(self, seed: int) -> None:
        self.env.seed(seed)

    def reset(self) -> None:
        self.obs, _ = self.env.reset()
        self.previous = self.obs[:4].copy()

    def step(self, action: np.ndarray) -> tuple[float, bool]:
        """(reward, Meta-World's success flag of this step)."""
        self.previous = self.obs[:4].copy()
        self.obs, reward, _, _, info = self.env.step(action.astype(np.float64))
        return float(reward), bool(info["success"])

    def image(self) -> np.ndarray:
        assert self.renderer is not None
        self.renderer.update_scene(self.env.data, camera=self.camera)
        image = self.renderer.render()
        return image if self.upright else image[::-1, ::-1]

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        self.env.close()


class MetaWorldVecEnv(InProcessVecEnv):
    """Envs first_index .. first_index + cfg.num_envs - 1 of a `metaworld/<task>` configuration, stepped in this
    process (the module docstring has the semantics)."""

    def __init__(self, cfg: EnvConfig, first_index: int = 0, camera: str = CAMERA):
        name = check_task(cfg.task)
        self._set_attributes(cfg, layout(cfg))
        self.first_index = first_index
        self.envs = [
            MetaWorldEnv(name, cfg.image_size, cfg.seed + first_index + i, camera) for i in range(cfg.num_envs)
        ]
        self.control_dt = self.envs[0].dt
        self.records = np.zeros(cfg.num_envs, record_dtype(self.layout))
        self.episodes = [_Episode() for _ in self.envs]

    def reset_records(self, seed: int | None = None) -> np.ndarray:
        """Resets every env; with `seed`, env i is first re-seeded with seed + i (its index in the whole
        configuration), so that the same seed gives the same episodes again."""
        self.records[...] = 0
        for i, env in enumerate(self.envs):
            if seed is not None:
                env.seed(seed + self.first_index + i)
            env.reset()
            self.episodes[i] = _Episode()
            self._write_observation(i)
        return self.records

    def step_records(self, actions: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        self.records[...] = 0
        for i, env in enumerate(self.envs):
            if active is not None and not active[i]:
                continue
            reward, success = env.step(np.clip(actions[i], -1.0, 1.0))
            episode = self.episodes[i]
            episode.steps += 1
            episode.ret += reward
            episode.success |= success
            r = self.records[i]
            r["reward"], r["success"] = reward, episode.success
            r["done"] = episode.steps >= EPISODE_LENGTH or (self.cfg.end_on_success and episode.success)
            if r["done"]:
                r["timeout"] = True  # Meta-World's episodes only end by truncation
                r["episode_return"] = episode.ret
                r["episode_length"] = episode.steps
                r["episode_success"] = episode.success
                r["episode_last_success"] = success
                env.reset()
                self.episodes[i] = _Episode()
            self._write_observation(i)
        return self.records

    def _write_observation(self, i: int) -> None:
        env, r = self.envs[i], self.records[i]
        if env.renderer is not None:
            r["image"] = env.image()
        hand = env.obs[:4]
        r["proprio"], r["state"] = hand, env.obs
        r["joint_position"] = hand
        r["joint_velocity"] = (hand - env.previous) / env.dt


class MetaWorldExpert:
    """Meta-World's scripted policy of the task for every env of an in-process MetaWorldVecEnv. It reads each
    env's float64 observation vector itself (what Observation.state holds in float32), as Meta-World runs it."""

    def __init__(self, env: MetaWorldVecEnv):
        # Meta-World's policies warn on every step whose gains exceed the action range, which the env clips anyway.
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
        self.env = env
        policy_class = ENV_POLICY_MAP[check_task(env.task)]
        self.policies = [policy_class() for _ in range(env.num_envs)]  # type: ignore[abstract]  # concrete subclasses

    def act(self, obs: Observation) -> np.ndarray:
        """(N, 4) float32 actions in [-1, 1] for the env's current observations (`obs`, the latest ones)."""
        del obs  # the same step's state, read at full precision from the envs
        actions = [policy.get_action(e.obs) for policy, e in zip(self.policies, self.env.envs, strict=True)]
        return np.clip(np.asarray(actions, np.float32), -1.0, 1.0)

    def close(self) -> None:
        pass


def make_expert(env: MetaWorldVecEnv) -> MetaWorldExpert:
    return MetaWorldExpert(env)
