"""PyBullet versions of PixMC's tasks behind one vectorised API (see docs/DESIGN.md, "sim/")."""
from sim.config import TASKS, EnvConfig
from sim.vec_env import LocalVecEnv, Observation


def make_vec_env(cfg: EnvConfig, num_workers: int = 1):
    """cfg.num_envs envs: in this process when num_workers == 1, else split over num_workers processes."""
    if num_workers == 1:
        return LocalVecEnv(cfg)
    from sim.worker import WorkerVecEnv
    return WorkerVecEnv(cfg, num_workers)


__all__ = ["TASKS", "EnvConfig", "Observation", "make_vec_env"]
