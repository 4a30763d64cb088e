"""The one-process PPO trainer and the `precontrol-train` entry point.

One loop: collect a rollout of `horizon` steps from `num_envs` environments (split across `num_workers` sim
processes), compute GAE, run PPO's update, log, checkpoint. Then a final deterministic evaluation. A run
directory receives metrics.jsonl / metrics.csv / tensorboard/, learning_curve.png, eval.md / eval.json,
config.json and checkpoints/.
"""

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

import torch

from learner.config_cli import add_config_arguments
from learner.metrics import MetricsLog, plot_learning_curve, progress_line, read_metrics
from learner.rl.actor_critic import ActorCritic, ActorCriticSpec, pixels_spec
from learner.rl.checkpoint import load_checkpoint, save_checkpoint
from learner.rl.config import PolicySetup, PPOConfig, TrainingBudget
from learner.rl.envs import EVAL_SEED_OFFSET, EpisodeWindow, make_sim_env
from learner.rl.evaluate import EvalResult, evaluate, final_evaluation
from learner.rl.observation import PolicyObservation, deterministic_policy
from learner.rl.ppo import PPO
from learner.rl.rollout import RolloutStorage


@dataclass
class TrainConfig(TrainingBudget, PolicySetup):
    """What to train, for how long, and how the one process runs it (the shared fields: learner.rl.config);
    PPO's own settings are in PPOConfig."""

    num_envs: int = 64
    """Parallel environments."""
    num_workers: int = 2
    """Sim worker processes the environments are split across (one per free core)."""
    horizon: int = 32
    """Steps per env per rollout (MVP: 32)."""
    seed: int = 0
    """Seed of the environments, network initialisation and action sampling."""
    run_dir: str = ""
    """Output directory; empty: runs/<UTC timestamp>."""
    eval_every: int = 0
    """Iterations between periodic deterministic evaluations; 0: only the final one."""
    target_success: float = 0.0
    """Stop once a periodic evaluation reaches this success rate; 0: train the whole budget."""
    torch_threads: int = 1
    """torch threads of the trainer process while it collects rollouts (the sim workers take the other cores)."""
    update_threads: int = 1
    """torch threads of the PPO update. One, because the update is many small matmuls, and with
    OMP_WAIT_POLICY=PASSIVE (deploy/env.sh: idle OpenMP threads sleep, so that processes sharing the cores do not
    spin) every parallel region pays a wake-up that costs more than a second thread gains (measured:
    docs/results/ppo-update-threads.md)."""
    resume: str = ""
    """Checkpoint stem to resume from (run_dir/checkpoints/iter_NNNNNN); its configs replace the flags."""

    def __post_init__(self):
        super().__post_init__()
        for name in ("num_envs", "num_workers", "horizon", "torch_threads", "update_threads"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TrainConfig.{name} must be positive, got {getattr(self, name)}")
        if self.eval_every and not self.eval_episodes:
            raise ValueError("eval_every needs eval_episodes > 0")
        if self.total_steps < self.num_envs * self.horizon:
            raise ValueError(
                f"total_steps {self.total_steps} is less than one rollout "
                f"(num_envs {self.num_envs} x horizon {self.horizon})"
            )

    @property
    def num_iterations(self) -> int:
        return self.total_steps // (self.num_envs * self.horizon)


def collect_rollout(
    env,
    actor_critic: ActorCritic,
    storage: RolloutStorage,
    policy_obs: dict[str, torch.Tensor],
    to_policy_obs: PolicyObservation,
    episodes: EpisodeWindow,
) -> dict[str, torch.Tensor]:
    """Fill `storage` with one rollout starting from `policy_obs`; returns the policy observation after it."""
    for step in range(storage.num_steps):
        with torch.no_grad():
            actions, log_probs, values = actor_critic.act(policy_obs)
        obs, rewards, dones, info = env.step(actions.clamp(-1.0, 1.0).numpy())
        storage.insert(
            step,
            policy_obs,
            actions,
            log_probs,
            values,
            torch.from_numpy(rewards),
            torch.from_numpy(dones),
            torch.from_numpy(info["timeout"]),
        )
        episodes.add(dones, info)
        policy_obs = to_policy_obs(obs)
    return policy_obs


def train(cfg: TrainConfig, ppo_cfg: PPOConfig, make_env=None) -> dict[str, float]:
    """Train, evaluate, write the run directory; returns the final evaluation's figures.

    make_env(task, num_envs, image_size, seed, num_workers) builds a vec env; default: sim.make_vec_env.
    """
    torch.set_num_threads(cfg.torch_threads)
    if make_env is None:
        make_env = make_sim_env
    trainer_state = {"global_step": 0, "iteration": 0, "train_seconds": 0.0}
    if cfg.resume:
        ppo, saved = load_checkpoint(cfg.resume)
        cfg = dataclasses.replace(TrainConfig(**saved["train_config"]), resume=cfg.resume)
        ppo_cfg = ppo.config
        trainer_state = saved
        run_dir = Path(cfg.run_dir)
    else:
        torch.manual_seed(cfg.seed)
        ppo_cfg = dataclasses.replace(ppo_cfg, num_iterations=cfg.num_iterations, seed=cfg.seed)
        run_dir = Path(cfg.run_dir or Path("runs") / datetime.now(UTC).strftime("%Y%m%d-%H%M%S"))
        cfg = dataclasses.replace(cfg, run_dir=str(run_dir))
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps({"train": asdict(cfg), "ppo": asdict(ppo_cfg)}, indent=2))

    encoder = None
    image_size = 0
    if cfg.obs_kind == "pixels":
        from learner.vision.encoder import load_encoder  # only the pixel path needs the ViT

        encoder = load_encoder(cfg.encoder)
        image_size = encoder.image_size
    to_policy_obs = PolicyObservation(cfg.obs_kind, encoder, cfg.pooling, with_state=cfg.asymmetric_critic)
    # Resumed runs restart their envs on a new seed so they do not replay the episodes already trained on.
    env = make_env(cfg.task, cfg.num_envs, image_size, cfg.seed + trainer_state["iteration"], cfg.num_workers)
    try:
        if not cfg.resume:
            if cfg.obs_kind == "oracle":
                spec = ActorCriticSpec("oracle", env.action_dim, state_dim=env.state_dim, init_std=cfg.init_std)
            else:
                assert encoder is not None  # loaded above for the pixel observations
                spec = pixels_spec(
                    env.action_dim,
                    env.proprio_dim,
                    encoder,
                    cfg.pooling,
                    init_std=cfg.init_std,
                    critic_state_dim=env.state_dim if cfg.asymmetric_critic else 0,
                    state_decoder=cfg.predict_state,
                )
            actor_critic = ActorCritic(spec)
            if encoder is not None:
                actor_critic.load_final_norm(encoder.final_norm_state())
            ppo = PPO(actor_critic, ppo_cfg)
        final = _train_loop(cfg, ppo, env, to_policy_obs, trainer_state, run_dir, make_env, image_size)
    finally:
        env.close()
    return final


def _evaluate(cfg: TrainConfig, ppo: PPO, to_policy_obs: PolicyObservation, make_env, image_size: int) -> EvalResult:
    eval_env = make_env(cfg.task, cfg.eval_envs, image_size, cfg.seed + EVAL_SEED_OFFSET, cfg.num_workers)
    try:
        return evaluate(eval_env, deterministic_policy(ppo.actor_critic, to_policy_obs), cfg.eval_episodes)
    finally:
        eval_env.close()


def _train_loop(
    cfg: TrainConfig,
    ppo: PPO,
    env,
    to_policy_obs: PolicyObservation,
    state: dict,
    run_dir: Path,
    make_env,
    image_size: int,
) -> dict[str, float]:
    ppo_cfg = ppo.config
    storage = RolloutStorage(cfg.horizon, cfg.num_envs, ppo.actor_critic.spec.obs_shapes, env.action_dim)
    episodes = EpisodeWindow()
    log = MetricsLog(run_dir, start_step=state["global_step"])
    policy_obs = to_policy_obs(env.reset())
    steps_per_iteration = cfg.num_envs * cfg.horizon
    reached_target = False

    def save(iteration: int) -> None:
        save_checkpoint(run_dir / "checkpoints" / f"iter_{iteration:06d}", ppo, {**state, "train_config": asdict(cfg)})

    while state["iteration"] < cfg.num_iterations and not reached_target:
        started = time.perf_counter()
        policy_obs = collect_rollout(env, ppo.actor_critic, storage, policy_obs, to_policy_obs, episodes)
        with torch.no_grad():
            next_value = ppo.actor_critic.value(policy_obs)
        batch = storage.batch(next_value, ppo_cfg)
        collected = time.perf_counter()
        torch.set_num_threads(cfg.update_threads)
        losses = ppo.update(batch)
        torch.set_num_threads(cfg.torch_threads)
        elapsed = time.perf_counter() - started
        state["iteration"] += 1
        state["global_step"] += steps_per_iteration
        state["train_seconds"] += elapsed

        row = {
            "global_step": state["global_step"],
            "iteration": state["iteration"],
            **episodes.means(),
            **losses,
            "charts/SPS": steps_per_iteration / elapsed,
            "time/rollout_seconds": collected - started,
            "time/update_seconds": elapsed - (collected - started),
            "time/train_seconds": state["train_seconds"],
            "eval/success_rate": float("nan"),
            "eval/episodic_return": float("nan"),
        }
        evaluated = bool(cfg.eval_every) and state["iteration"] % cfg.eval_every == 0
        if evaluated:
            result = _evaluate(cfg, ppo, to_policy_obs, make_env, image_size)
            row["eval/success_rate"], row["eval/episodic_return"] = result.success_rate, result.mean_return
            reached_target = cfg.target_success > 0 and result.success_rate >= cfg.target_success
        log.write(row)
        mean_sps = state["global_step"] / state["train_seconds"]
        print(
            progress_line(
                "train",
                state["iteration"],
                cfg.num_iterations,
                state["global_step"],
                cfg.num_iterations * steps_per_iteration,
                mean_sps,
                row,
            )
            + (f" | eval {row['eval/success_rate']:.2f}" if evaluated else ""),
            flush=True,
        )
        if state["iteration"] % cfg.checkpoint_every == 0 or state["iteration"] == cfg.num_iterations or reached_target:
            save(state["iteration"])
            plot_learning_curve(read_metrics(log.jsonl_path), run_dir / "learning_curve.png", cfg.task)

    summary = {
        "task": cfg.task,
        "obs_kind": cfg.obs_kind,
        "env_steps": state["global_step"],
        "iterations": state["iteration"],
        "train_seconds": round(state["train_seconds"], 1),
    }
    final = final_evaluation(
        run_dir,
        summary,
        lambda: make_env(cfg.task, cfg.eval_envs, image_size, cfg.seed + EVAL_SEED_OFFSET, cfg.num_workers),
        deterministic_policy(ppo.actor_critic, to_policy_obs),
        cfg.eval_episodes,
        "train",
    )
    plot_learning_curve(read_metrics(log.jsonl_path), run_dir / "learning_curve.png", cfg.task)
    log.close()
    return final


# PPO fields that the trainer derives: the schedule length from the budget, the shuffler seed from --seed.
DERIVED_PPO_FIELDS = ("num_iterations", "seed")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="precontrol-train",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_config_arguments(parser.add_argument_group("training"), TrainConfig)
    add_config_arguments(parser.add_argument_group("PPO"), PPOConfig, skip=DERIVED_PPO_FIELDS)
    return parser


def main(argv: list[str] | None = None) -> None:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    args = vars(build_parser().parse_args(argv))
    try:
        cfg = TrainConfig(**{f.name: args[f.name] for f in dataclasses.fields(TrainConfig)})
        ppo_cfg = PPOConfig(
            **{f.name: args[f.name] for f in dataclasses.fields(PPOConfig) if f.name not in DERIVED_PPO_FIELDS}
        )
    except ValueError as error:
        sys.exit(f"precontrol-train: {error}")
    if cfg.resume:
        print(f"[train] resuming {cfg.resume}: its saved configuration replaces the other flags", flush=True)
    train(cfg, ppo_cfg)


if __name__ == "__main__":
    main()
