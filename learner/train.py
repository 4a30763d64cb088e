"""The one-process PPO trainer and the `precontrol-train` entry point.

One loop: collect a rollout of `horizon` steps from `num_envs` environments (split across `num_workers` sim
processes), compute GAE, run PPO's update, log, checkpoint. Then a final deterministic evaluation. A run
directory receives metrics.jsonl / metrics.csv, learning_curve.png, eval.md / eval.json, config.json and
checkpoints/.
"""
import argparse
import ast
import dataclasses
import inspect
import json
import math
import os
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

from learner.actor_critic import ActorCritic, ActorCriticSpec
from learner.checkpoint import load_checkpoint, save_checkpoint
from learner.evaluate import EvalResult, evaluate
from learner.metrics import MetricsLog, plot_learning_curve, read_metrics, write_eval_summary
from learner.ppo import PPO, PPOConfig
from learner.rollout import RolloutStorage

EVAL_SEED_OFFSET = 1_000_000
"""Added to the training seed for evaluation envs, so evaluation episodes are not training episodes."""


@dataclass
class TrainConfig:
    """What to train and for how long; PPO's own settings are in PPOConfig."""

    task: str = "FrankaReach"
    """Task name (sim.TASKS)."""
    obs_kind: str = "oracle"
    """"oracle" (state vector) or "pixels" (frozen encoder embedding + proprio)."""
    encoder: str = "default"
    """Encoder for obs_kind "pixels": "default", "random" or a checkpoint path (learner.encoder.load_encoder)."""
    num_envs: int = 64
    """Parallel environments."""
    num_workers: int = 2
    """Sim worker processes the environments are split across (one per free core)."""
    horizon: int = 32
    """Steps per env per rollout (MVP: 32)."""
    total_steps: int = 600_000
    """Env-step budget; iterations = total_steps // (num_envs * horizon). The default brings FrankaReach from
    oracle state to >= 95% evaluation success (MVP spends 4.1M steps: a GPU budget)."""
    seed: int = 0
    """Seed of the environments, network initialisation and action sampling."""
    run_dir: str = ""
    """Output directory; empty: runs/<UTC timestamp>."""
    checkpoint_every: int = 25
    """Iterations between checkpoints (the last iteration is always saved)."""
    eval_every: int = 0
    """Iterations between periodic deterministic evaluations; 0: only the final one."""
    eval_episodes: int = 100
    """Episodes in each evaluation."""
    eval_envs: int = 25
    """Environments of the evaluation env (in num_workers processes)."""
    target_success: float = 0.0
    """Stop once a periodic evaluation reaches this success rate; 0: train the whole budget."""
    torch_threads: int = 1
    """torch threads of the trainer process while it collects rollouts (the sim workers take the other cores)."""
    update_threads: int = 1
    """torch threads of the PPO update. One: the update is many small matmuls, and with OMP_WAIT_POLICY=PASSIVE
    (deploy/env.sh: idle OpenMP threads sleep, so that processes sharing the cores do not spin) every parallel
    region pays a wake-up; measured on 2 cores, FrankaReach oracle, 64 envs: 0.27 s per update on one thread,
    0.51 s on two (0.25 s on two with spinning threads, which steal the cores of other processes)."""
    resume: str = ""
    """Checkpoint stem to resume from (run_dir/checkpoints/iter_NNNNNN); its configs replace the flags."""

    def __post_init__(self):
        if self.obs_kind not in ("oracle", "pixels"):
            raise ValueError(f"obs_kind must be 'oracle' or 'pixels', got {self.obs_kind!r}")
        for name in ("num_envs", "num_workers", "horizon", "total_steps", "checkpoint_every", "eval_episodes",
                     "eval_envs", "torch_threads", "update_threads"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TrainConfig.{name} must be positive, got {getattr(self, name)}")
        if self.total_steps < self.num_envs * self.horizon:
            raise ValueError(f"total_steps {self.total_steps} is less than one rollout "
                             f"(num_envs {self.num_envs} x horizon {self.horizon})")

    @property
    def num_iterations(self) -> int:
        return self.total_steps // (self.num_envs * self.horizon)


class EpisodeWindow:
    """Figures of the last `size` finished training episodes."""

    def __init__(self, size: int = 100):
        self.successes, self.returns, self.lengths = deque(maxlen=size), deque(maxlen=size), deque(maxlen=size)

    def add(self, done: np.ndarray, info: dict[str, np.ndarray]) -> None:
        for i in np.flatnonzero(done):
            self.successes.append(float(info["episode_success"][i]))
            self.returns.append(float(info["episode_return"][i]))
            self.lengths.append(float(info["episode_length"][i]))

    def means(self) -> dict[str, float]:
        def mean(values):
            return float(np.mean(values)) if values else float("nan")
        return {"charts/success_rate": mean(self.successes), "charts/episodic_return": mean(self.returns),
                "charts/episodic_length": mean(self.lengths)}


class PolicyObservation:
    """Turns the env's batched Observation into the policy's tensors: {"state"} or {"embedding", "proprio"}."""

    def __init__(self, obs_kind: str, encoder=None):
        if obs_kind == "pixels" and encoder is None:
            raise ValueError("obs_kind 'pixels' needs an encoder")
        self.obs_kind, self.encoder = obs_kind, encoder

    def __call__(self, obs) -> dict[str, torch.Tensor]:
        if self.obs_kind == "oracle":
            return {"state": torch.as_tensor(obs.state, dtype=torch.float32)}
        if obs.image is None:
            raise ValueError("obs_kind 'pixels' needs an env that renders images (image_size > 0)")
        with torch.inference_mode():
            embedding = torch.as_tensor(self.encoder.encode(obs.image), dtype=torch.float32)
        return {"embedding": embedding.clone(), "proprio": torch.as_tensor(obs.proprio, dtype=torch.float32)}


def collect_rollout(env, actor_critic: ActorCritic, storage: RolloutStorage, policy_obs: dict[str, torch.Tensor],
                    to_policy_obs: PolicyObservation, episodes: EpisodeWindow) -> dict[str, torch.Tensor]:
    """Fill `storage` with one rollout starting from `policy_obs`; returns the policy observation after it."""
    for step in range(storage.num_steps):
        with torch.no_grad():
            actions, log_probs, values = actor_critic.act(policy_obs)
        obs, rewards, dones, info = env.step(actions.clamp(-1.0, 1.0).numpy())
        storage.insert(step, policy_obs, actions, log_probs, values, torch.from_numpy(rewards),
                       torch.from_numpy(dones), torch.from_numpy(info["timeout"]))
        episodes.add(dones, info)
        policy_obs = to_policy_obs(obs)
    return policy_obs


def deterministic_policy(actor_critic: ActorCritic, to_policy_obs: PolicyObservation):
    """Observation -> (N, A) numpy actions: the policy mean (evaluation)."""
    def policy(obs) -> np.ndarray:
        with torch.no_grad():
            return actor_critic.act_deterministic(to_policy_obs(obs)).numpy()
    return policy


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m{secs:02d}s" if hours else f"{minutes}m{secs:02d}s"


def progress_line(iteration: int, num_iterations: int, global_step: int, total_steps: int, sps: float,
                  row: dict[str, float]) -> str:
    eta = max(0, total_steps - global_step) / sps if sps > 0 else float("inf")
    return (f"[train] iter {iteration}/{num_iterations} | steps {global_step:,}/{total_steps:,} | {sps:,.0f} steps/s"
            f" | ETA {format_duration(eta)} | success {row['charts/success_rate']:.2f}"
            f" | return {row['charts/episodic_return']:.1f} | kl {row['losses/approx_kl']:.4f}")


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
        run_dir = Path(cfg.run_dir or Path("runs") / datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S"))
        cfg = dataclasses.replace(cfg, run_dir=str(run_dir))
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps({"train": asdict(cfg), "ppo": asdict(ppo_cfg)}, indent=2))

    encoder = None
    image_size = 0
    if cfg.obs_kind == "pixels":
        from learner.encoder import load_encoder  # only the pixel path needs the ViT
        encoder = load_encoder(cfg.encoder)
        image_size = encoder.image_size
    to_policy_obs = PolicyObservation(cfg.obs_kind, encoder)
    # Resumed runs restart their envs on a new seed so they do not replay the episodes already trained on.
    env = make_env(cfg.task, cfg.num_envs, image_size, cfg.seed + trainer_state["iteration"], cfg.num_workers)
    try:
        if not cfg.resume:
            if cfg.obs_kind == "oracle":
                spec = ActorCriticSpec("oracle", env.action_dim, state_dim=env.state_dim)
            else:
                spec = ActorCriticSpec("pixels", env.action_dim, embed_dim=encoder.embed_dim,
                                       proprio_dim=env.proprio_dim)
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


def _train_loop(cfg: TrainConfig, ppo: PPO, env, to_policy_obs: PolicyObservation, state: dict, run_dir: Path,
                make_env, image_size: int) -> dict[str, float]:
    ppo_cfg = ppo.config
    storage = RolloutStorage(cfg.horizon, cfg.num_envs, ppo.actor_critic.spec.obs_shapes, env.action_dim)
    episodes = EpisodeWindow()
    log = MetricsLog(run_dir)
    policy_obs = to_policy_obs(env.reset())
    steps_per_iteration = cfg.num_envs * cfg.horizon
    reached_target = False

    def save(iteration: int) -> None:
        save_checkpoint(run_dir / "checkpoints" / f"iter_{iteration:06d}", ppo,
                        {**state, "train_config": asdict(cfg)})

    while state["iteration"] < cfg.num_iterations and not reached_target:
        started = time.perf_counter()
        policy_obs = collect_rollout(env, ppo.actor_critic, storage, policy_obs, to_policy_obs, episodes)
        with torch.no_grad():
            next_value = ppo.actor_critic.value(policy_obs)
        batch = storage.batch(next_value, ppo_cfg.gamma, ppo_cfg.gae_lambda, ppo_cfg.bootstrap_on_timeout)
        collected = time.perf_counter()
        torch.set_num_threads(cfg.update_threads)
        losses = ppo.update(batch)
        torch.set_num_threads(cfg.torch_threads)
        elapsed = time.perf_counter() - started
        state["iteration"] += 1
        state["global_step"] += steps_per_iteration
        state["train_seconds"] += elapsed

        row = {"global_step": state["global_step"], "iteration": state["iteration"], **episodes.means(), **losses,
               "charts/SPS": steps_per_iteration / elapsed, "time/rollout_seconds": collected - started,
               "time/update_seconds": elapsed - (collected - started), "time/train_seconds": state["train_seconds"],
               "eval/success_rate": float("nan"), "eval/episodic_return": float("nan")}
        evaluated = bool(cfg.eval_every) and state["iteration"] % cfg.eval_every == 0
        if evaluated:
            result = _evaluate(cfg, ppo, to_policy_obs, make_env, image_size)
            row["eval/success_rate"], row["eval/episodic_return"] = result.success_rate, result.mean_return
            reached_target = cfg.target_success > 0 and result.success_rate >= cfg.target_success
        log.write(row)
        mean_sps = state["global_step"] / state["train_seconds"]
        print(progress_line(state["iteration"], cfg.num_iterations, state["global_step"],
                            cfg.num_iterations * steps_per_iteration, mean_sps, row)
              + (f" | eval {row['eval/success_rate']:.2f}" if evaluated else ""), flush=True)
        if state["iteration"] % cfg.checkpoint_every == 0 or state["iteration"] == cfg.num_iterations or reached_target:
            save(state["iteration"])
            plot_learning_curve(read_metrics(log.jsonl_path), run_dir / "learning_curve.png", cfg.task)

    result = _evaluate(cfg, ppo, to_policy_obs, make_env, image_size)
    final = {"task": cfg.task, "obs_kind": cfg.obs_kind, "env_steps": state["global_step"],
             "iterations": state["iteration"], "train_seconds": round(state["train_seconds"], 1),
             "episodes": result.num_episodes, "success_rate": result.success_rate,
             "mean_return": result.mean_return, "mean_length": result.mean_length}
    write_eval_summary(run_dir, {"final (deterministic)": final})
    plot_learning_curve(read_metrics(log.jsonl_path), run_dir / "learning_curve.png", cfg.task)
    print(f"[train] final evaluation over {result.num_episodes} episodes: success {result.success_rate:.3f}, "
          f"return {result.mean_return:.1f} -> {run_dir / 'eval.md'}", flush=True)
    return final


def make_sim_env(task: str, num_envs: int, image_size: int, seed: int, num_workers: int):
    """A sim vec env (sim imports lazily: the trainer's tests may use a toy env instead)."""
    from sim import EnvConfig, make_vec_env
    return make_vec_env(EnvConfig(task=task, num_envs=num_envs, image_size=image_size, seed=seed),
                        num_workers=min(num_workers, num_envs))


def field_docs(cls) -> dict[str, str]:
    """The docstring under each field of a dataclass, read from its source (they are the --help texts)."""
    body = ast.parse(inspect.getsource(cls)).body[0].body
    docs = {}
    for node, following in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant) and isinstance(following.value.value, str)):
            docs[node.target.id] = following.value.value
    return docs


# PPO fields that the trainer derives: the schedule length from the budget, the shuffler seed from --seed.
DERIVED_PPO_FIELDS = ("num_iterations", "seed")


def add_config_arguments(parser, cls, skip: tuple[str, ...] = ()) -> None:
    """One --flag per field of the dataclass `cls` (booleans as --flag / --no-flag), its docstring as the help,
    on an argparse parser or argument group; fields named in `skip` get none."""
    docs = {name: doc.replace("%", "%%") for name, doc in field_docs(cls).items()}  # argparse %-formats help
    for field in dataclasses.fields(cls):
        if field.name in skip:
            continue
        flag = "--" + field.name.replace("_", "-")
        if field.type is bool:
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=field.default,
                                help=docs.get(field.name, ""))
        else:
            parser.add_argument(flag, type=field.type, default=field.default, help=docs.get(field.name, ""))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="precontrol-train", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_config_arguments(parser.add_argument_group("training"), TrainConfig)
    add_config_arguments(parser.add_argument_group("PPO"), PPOConfig, skip=DERIVED_PPO_FIELDS)
    return parser


def main(argv: list[str] | None = None) -> None:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    args = vars(build_parser().parse_args(argv))
    try:
        cfg = TrainConfig(**{f.name: args[f.name] for f in dataclasses.fields(TrainConfig)})
        ppo_cfg = PPOConfig(**{f.name: args[f.name] for f in dataclasses.fields(PPOConfig)
                               if f.name not in DERIVED_PPO_FIELDS})
    except ValueError as error:
        sys.exit(f"precontrol-train: {error}")
    if cfg.resume:
        print(f"[train] resuming {cfg.resume}: its saved configuration replaces the other flags", flush=True)
    train(cfg, ppo_cfg)


if __name__ == "__main__":
    main()
