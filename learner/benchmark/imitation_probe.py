"""Closed-loop imitation probe: can MVP's policy network, on these frozen features, do the task at all?

learner.benchmark.probe asks whether an embedding predicts the goal's position; this asks what control needs, in minutes
rather than a long RL run. The task's scripted expert (sim.experts) labels every observation visited, and the
actor of MVP's actor-critic (learner.rl.actor_critic: the same trainable norm, projections and MLP that PPO trains)
learns to imitate it by DAgger (Ross et al. 2011): iteration 0 follows the expert, iteration k acts with the
expert's action with probability 0.5**k per step and with its own otherwise, and every visited observation joins
the data set. After each iteration the policy is evaluated alone, deterministically. Features that do not let
imitation approach the expert's success will not let PPO do so either; oracle state ("state") is the upper bound.

    python -m learner.benchmark.imitation_probe [--features state,default,random] [--task FrankaReach]
        [--out runs/imitation]

Prints a progress line per iteration, a table and one JSON line; writes imitation.json and imitation.png
(success against DAgger iteration, one line per feature set) to --out.
"""

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from learner.config_cli import add_config_arguments  # noqa: E402
from learner.metrics import format_duration, save_figure  # noqa: E402
from learner.rl.actor_critic import ActorCritic, ActorCriticSpec  # noqa: E402
from learner.rl.evaluate import evaluate  # noqa: E402
from learner.rl.observation import PolicyObservation, deterministic_policy  # noqa: E402
from learner.vision.encoder import load_encoder  # noqa: E402

STATE = "state"
"""The feature set name of the oracle state (the upper bound); any other name is a load_encoder source."""


@dataclass(frozen=True)
class ImitationProbeConfig:
    task: str = "FrankaReach"
    """A task with a scripted expert (sim.experts)."""
    num_envs: int = 16
    """Envs stepped together, in this process (the expert reads their internals)."""
    iterations: int = 8
    """DAgger iterations; the expert's share of actions halves with each one after the first."""
    steps_per_iteration: int = 400
    """Control steps of every env per iteration (FrankaReach: two episodes)."""
    epochs: int = 15
    """Passes over the whole data set after each iteration."""
    batch_size: int = 256
    """Samples per gradient step."""
    learning_rate: float = 1e-3
    """Adam's learning rate."""
    eval_episodes: int = 32
    """Episodes of the policy alone after each iteration."""
    seed: int = 0
    """Seeds the envs, the network and the expert's share."""


def imitate(cfg: ImitationProbeConfig, features: str, precision: str = "auto", log=print) -> dict:
    """DAgger on one feature set -> {"iterations": [{iteration, samples, loss, success, return}], "expert_success",
    "best_success", "final_success", "minutes"}."""
    from sim import EnvConfig
    from sim.experts import make_expert
    from sim.vec_env import LocalVecEnv

    torch.manual_seed(cfg.seed)
    encoder = None if features == STATE else load_encoder(features, precision=precision)
    image_size = 0 if encoder is None else encoder.image_size
    env = LocalVecEnv(EnvConfig(task=cfg.task, num_envs=cfg.num_envs, image_size=image_size, seed=cfg.seed))
    expert = make_expert(env)
    try:
        if encoder is None:
            spec = ActorCriticSpec("oracle", env.action_dim, state_dim=env.state_dim)
        else:
            spec = ActorCriticSpec("pixels", env.action_dim, embed_dim=encoder.embed_dim, proprio_dim=env.proprio_dim)
        actor_critic = ActorCritic(spec)
        if encoder is not None:
            actor_critic.load_final_norm(encoder.final_norm_state())
        to_policy_obs = PolicyObservation(spec.obs_kind, encoder)
        policy = deterministic_policy(actor_critic, to_policy_obs)
        optimizer = torch.optim.Adam(actor_critic.parameters(), lr=cfg.learning_rate)
        rng = np.random.default_rng(cfg.seed)
        observations: list[dict[str, torch.Tensor]] = []
        labels: list[np.ndarray] = []
        rows, started = [], time.perf_counter()
        reference = evaluate(env, expert.act, cfg.eval_episodes).success_rate  # what imitation can reach at best
        for iteration in range(cfg.iterations):
            expert_share = 1.0 if iteration == 0 else 0.5**iteration
            obs = env.reset()
            for _ in range(cfg.steps_per_iteration):
                policy_obs, label = to_policy_obs(obs), expert.act(obs)
                observations.append(policy_obs)
                labels.append(label)
                with torch.no_grad():
                    own = actor_critic.act_deterministic(policy_obs).numpy()
                use_expert = rng.random((cfg.num_envs, 1)) < expert_share
                obs = env.step(np.clip(np.where(use_expert, label, own), -1.0, 1.0))[0]
            data = {k: torch.cat([o[k] for o in observations]) for k in spec.obs_shapes}
            target = torch.from_numpy(np.concatenate(labels))
            loss = fit(actor_critic, optimizer, data, target, cfg)
            result = evaluate(env, policy, cfg.eval_episodes)
            rows.append(
                {
                    "iteration": iteration,
                    "samples": len(target),
                    "loss": round(loss, 5),
                    "success": result.success_rate,
                    "return": round(result.mean_return, 1),
                }
            )
            elapsed, done = time.perf_counter() - started, iteration + 1
            log(
                f"[imitation] {features}: iteration {done}/{cfg.iterations} success "
                f"{result.success_rate:.2f} (expert {reference:.2f}), loss {loss:.4f} on {len(target):,} samples, "
                f"{format_duration(elapsed)}, ETA {format_duration(elapsed / done * (cfg.iterations - done))}"
            )
    finally:
        expert.close()
        env.close()
    successes = [r["success"] for r in rows]
    return {
        "iterations": rows,
        "expert_success": reference,
        "best_success": max(successes),
        "final_success": successes[-1],
        "minutes": round((time.perf_counter() - started) / 60, 1),
    }


def fit(
    actor_critic: ActorCritic,
    optimizer: torch.optim.Optimizer,
    data: dict[str, torch.Tensor],
    target: torch.Tensor,
    cfg: ImitationProbeConfig,
) -> float:
    """cfg.epochs of mean-squared error between the policy mean and the expert's actions (M, A) on all of data
    (each (M, ...)) -> the last epoch's mean loss."""
    total = len(target)
    for _ in range(cfg.epochs):
        order, losses = torch.randperm(total), []
        for start in range(0, total, cfg.batch_size):
            batch = order[start : start + cfg.batch_size]
            prediction = actor_critic.act_deterministic({k: v[batch] for k, v in data.items()})
            loss = torch.nn.functional.mse_loss(prediction, target[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
    return float(np.mean(losses))


def plot_success(path: Path, results: dict[str, dict], task: str) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, result in results.items():
        rows = result["iterations"]
        ax.plot([r["iteration"] for r in rows], [r["success"] for r in rows], marker="o", label=name)
    expert = max(r["expert_success"] for r in results.values())
    ax.axhline(expert, color="k", ls="--", lw=0.8, label="expert")
    ax.set_xlabel("DAgger iteration")
    ax.set_ylabel("success rate, policy alone")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{task}: imitation of the scripted expert on frozen features", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument(
        "--features",
        default=f"{STATE},default,random",
        help=f"comma-separated: {STATE!r} (oracle state) or load_encoder sources",
    )
    parser.add_argument("--precision", default="auto", help="encoder precision: auto, fp32, bf16")
    parser.add_argument("--out", default="runs/imitation")
    add_config_arguments(parser, ImitationProbeConfig)
    args = parser.parse_args(argv)
    cfg = ImitationProbeConfig(**{k: getattr(args, k) for k in ImitationProbeConfig.__dataclass_fields__})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for features in args.features.split(","):
        results[features] = imitate(cfg, features, args.precision, log=lambda line: print(line, flush=True))
        summary = {
            "probe": f"{cfg.task}: DAgger imitation of the scripted expert on frozen features",
            "config": asdict(cfg),
            "results": results,
        }
        (out / "imitation.json").write_text(json.dumps(summary, indent=1))  # after each: a long run keeps its parts
        plot_success(out / "imitation.png", results, cfg.task)
    print(f"{'features':>40} | expert | best | final | minutes")
    for name, r in results.items():
        print(
            f"{name:>40} | {r['expert_success']:6.2f} | {r['best_success']:4.2f} | {r['final_success']:5.2f} | "
            f"{r['minutes']:7.1f}"
        )
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
