"""Training runs, bundles and arm keys for the policy tests, without training: a freshly initialised pixel
actor-critic for FrankaReach over the "random" encoder, saved by learner.rl.checkpoint exactly as
learner.rl.train saves one."""

import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import torch

from learner.deployment.arming import load_arm_key, new_arm_key_file
from learner.deployment.bundle import export_bundle
from learner.rl.actor_critic import ActorCritic, pixels_spec
from learner.rl.checkpoint import save_checkpoint
from learner.rl.ppo import PPO, PPOConfig
from learner.rl.train import TrainConfig
from learner.vision.encoder import load_encoder

FRANKA_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8)) + ("panda_finger_joint1", "panda_finger_joint2")


def make_run(
    run_dir: Path,
    action_bias: list[float] | None = None,
    iteration: int = 3,
    encoder_source: str = "random",
    graph: bool = False,
    pooling: str = "embedding",
) -> Path:
    """A run directory with one checkpoint (iter_<iteration>). action_bias (9,): added to the actor head's bias,
    so the policy mean saturates there (a policy that pushes joints against their limits). encoder_source, pooling:
    as TrainConfig's. graph: the checkpoint's trainer state as the graph's learner node writes it."""
    encoder = load_encoder(encoder_source, precision="fp32", device="cpu")
    torch.manual_seed(0)
    actor_critic = ActorCritic(pixels_spec(len(FRANKA_JOINTS), 2 * len(FRANKA_JOINTS), encoder, pooling))
    actor_critic.load_final_norm(encoder.final_norm_state())
    if action_bias is not None:
        with torch.no_grad():
            actor_critic.actor[-1].bias += torch.tensor(action_bias, dtype=torch.float32)
    cfg = TrainConfig(
        task="FrankaReach",
        obs_kind="pixels",
        encoder=encoder_source,
        pooling=pooling,
        num_envs=4,
        horizon=8,
        total_steps=32 * iteration,
        run_dir=str(run_dir),
    )
    ppo = PPO(actor_critic, PPOConfig(num_iterations=iteration))
    state = {"global_step": 32 * iteration, "iteration": iteration, "train_seconds": 1.0, "train_config": asdict(cfg)}
    if graph:
        from nodes.learner_node import LearnerNodeConfig  # rclpy: only where a test asks for it

        learner = LearnerNodeConfig(encoder=encoder_source, total_steps=32 * iteration, samples_per_update=32)
        state = {
            "global_step": 32 * iteration,
            "version": iteration,
            "updates": iteration,
            "train_seconds": 1.0,
            "learner_config": asdict(learner),
        }
    save_checkpoint(run_dir / "checkpoints" / f"iter_{iteration:06d}", ppo, state)
    return run_dir


def make_bundle(tmp_path: Path, action_bias: list[float] | None = None, encoder_source: str = "random") -> Path:
    run = make_run(tmp_path / "run", action_bias, encoder_source=encoder_source)
    return export_bundle(run, tmp_path / "bundle")


def make_arm_key(directory: Path) -> tuple[Path, bytes]:
    """A new arm key file in `directory` -> (its path, the key)."""
    path = directory / "arm.key"
    new_arm_key_file(path)
    return path, load_arm_key(path)


def bundle_command(*args: str) -> subprocess.CompletedProcess:
    """`python -m learner.deployment.bundle <args>` as a user runs it, from the repository root (stdout, stderr)."""
    return subprocess.run(
        [sys.executable, "-m", "learner.deployment.bundle", *args],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
        timeout=120,
    )
