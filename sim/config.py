"""Env configuration and the task registry: task names are robot name + task kind ("FrankaReach")."""
import importlib
from dataclasses import dataclass

from sim.robot_spec import RobotSpec
from sim.tasks import TASK_TYPES

ROBOTS = {"Franka": ("sim.franka", "FRANKA"), "Kuka": ("sim.kuka_allegro", "KUKA_ALLEGRO")}
"""Robot name -> (module, attribute) of its RobotSpec, imported on first use."""
TASKS = tuple(robot + kind for robot in ROBOTS for kind in TASK_TYPES)
"""The 8 task names: FrankaReach, FrankaCabinet, FrankaPick, FrankaMove, KukaReach, ... KukaMove."""


@dataclass(frozen=True)
class EnvConfig:
    task: str = "FrankaReach"
    """One of TASKS."""
    num_envs: int = 8
    """Envs in the vectorised env (split over the worker processes)."""
    image_size: int = 64
    """Side of the square wrist-camera image in pixels (224 = PixMC's full size); 0 = no rendering."""
    seed: int = 0
    """Env i is seeded with seed + i, whichever process runs it."""

    def __post_init__(self):
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; expected one of {list(TASKS)}")
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {self.num_envs}")
        if self.image_size < 0:
            raise ValueError(f"image_size must be >= 0 (0 = no rendering), got {self.image_size}")

    @property
    def robot_name(self) -> str:
        return next(r for r in ROBOTS if self.task.startswith(r))

    @property
    def task_kind(self) -> str:
        return self.task[len(self.robot_name):]


def robot_spec(robot_name: str) -> RobotSpec:
    """The RobotSpec of a robot, importing its module lazily (the Kuka's may not be installed)."""
    module_name, attribute = ROBOTS[robot_name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        raise RuntimeError(f"robot {robot_name} is not available: {module_name} cannot be imported ({e})") from e
    return getattr(module, attribute)
