"""Policy evaluation on a vectorised environment: success rate, return and length over finished episodes.

The policy is any function from a batched Observation to (N, A) actions, so the same evaluation serves
precontrol's deterministic ActorCritic and other libraries' policies (bench/ppo_vs_sb3.py).
"""

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from learner.metrics import write_eval_summary


@dataclass
class EvalResult:
    """Figures over the evaluated episodes."""

    num_episodes: int
    """Episodes counted."""
    success_rate: float
    """Fraction of episodes that succeeded (10 consecutive steps at the goal condition)."""
    mean_return: float
    """Mean undiscounted episode return."""
    mean_length: float
    """Mean episode length in env steps."""
    env_steps: int
    """Env steps the evaluation simulated (the counted episodes' steps: an env that finished its quota stops)."""


def evaluate(
    env, policy: Callable[..., np.ndarray], num_episodes: int, seed: int | None = None, pass_active: bool = False
) -> EvalResult:
    """Run `policy` on `env` (reset first, re-seeded with `seed` if given) until each env has finished
    ceil(num_episodes / N) episodes.

    pass_active: call policy(obs, active), active (N,) bool marking the envs whose episodes still count, so that
    a policy with a costly observation (a frozen encoder) can skip the others; their actions are not used
    for anything counted (they are zero below).

    Counting a fixed number of episodes per env, rather than the first episodes to finish, keeps short
    (early-reset) episodes from being over-represented.
    """
    if num_episodes <= 0:
        raise ValueError(f"num_episodes must be positive, got {num_episodes}")
    quota = math.ceil(num_episodes / env.num_envs)
    finished = np.zeros(env.num_envs, dtype=int)
    successes, returns, lengths = [], [], []
    obs = env.reset() if seed is None else env.reset(seed=seed)
    env_steps = 0
    while (finished < quota).any():
        active = finished < quota
        actions = policy(obs, active) if pass_active else policy(obs)
        if pass_active:
            actions = np.where(active[:, None], actions, 0.0)
        # Envs that finished their quota step no more: their later episodes would not count.
        obs, _reward, done, info = env.step(np.clip(actions, -1.0, 1.0).astype(np.float32), active=active)
        env_steps += int(active.sum())
        for i in np.flatnonzero(done & (finished < quota)):
            successes.append(bool(info["episode_success"][i]))
            returns.append(float(info["episode_return"][i]))
            lengths.append(float(info["episode_length"][i]))
            finished[i] += 1
    return EvalResult(
        num_episodes=len(successes),
        success_rate=float(np.mean(successes)),
        mean_return=float(np.mean(returns)),
        mean_length=float(np.mean(lengths)),
        env_steps=env_steps,
    )


def final_evaluation(
    run_dir: Path,
    summary: dict,
    make_env: Callable[[], Any],
    policy: Callable[[Any], np.ndarray],
    num_episodes: int,
    log_prefix: str,
) -> dict:
    """A trainer's last step: `policy` (deterministic) on a fresh env from make_env() for num_episodes episodes
    (0: none), its figures added to `summary`, written to <run_dir>/eval.md and eval.json, and one line printed.
    -> the summary with the figures."""
    final = dict(summary)
    if num_episodes > 0:
        env = make_env()
        try:
            result = evaluate(env, policy, num_episodes)
        finally:
            env.close()
        final.update(
            episodes=result.num_episodes,
            success_rate=result.success_rate,
            mean_return=result.mean_return,
            mean_length=result.mean_length,
        )
        print(
            f"[{log_prefix}] final evaluation over {result.num_episodes} episodes: success "
            f"{result.success_rate:.3f}, return {result.mean_return:.1f} -> {Path(run_dir) / 'eval.md'}",
            flush=True,
        )
    write_eval_summary(run_dir, {"final (deterministic)": final})
    return final


def main(argv: list[str] | None = None) -> None:
    """`python -m learner.rl.evaluate CHECKPOINT`: deterministic evaluation of a saved policy on its task."""
    import argparse
    import json

    from learner.rl.checkpoint import checkpoint_paths, load_policy, run_settings
    from learner.rl.envs import EVAL_SEED_OFFSET, make_sim_env
    from learner.rl.observation import PolicyObservation, deterministic_policy

    parser = argparse.ArgumentParser(prog="python -m learner.rl.evaluate", description=main.__doc__)
    parser.add_argument("checkpoint", help="checkpoint stem or file (run/checkpoints/iter_NNNNNN)")
    parser.add_argument("--episodes", type=int, default=100, help="episodes to evaluate")
    parser.add_argument("--num-envs", type=int, default=25, help="evaluation environments")
    parser.add_argument(
        "--num-workers", type=int, default=2, help="sim worker processes (1: the envs run in this process)"
    )
    args = parser.parse_args(argv)
    policy = load_policy(args.checkpoint)
    run = run_settings(json.loads(checkpoint_paths(args.checkpoint)[1].read_text()))
    encoder, image_size = None, 0
    if policy.spec.obs_kind == "pixels":
        from learner.vision.encoder import load_encoder

        encoder = load_encoder(run.encoder)
        image_size = encoder.image_size
    env = make_sim_env(run.task, args.num_envs, image_size, run.seed + EVAL_SEED_OFFSET, args.num_workers)
    try:
        result = evaluate(
            env,
            deterministic_policy(policy, PolicyObservation(policy.spec.obs_kind, encoder, policy.spec.pooling)),
            args.episodes,
        )
    finally:
        env.close()
    print(json.dumps({"checkpoint": args.checkpoint, "task": run.task, **result.__dict__}))


if __name__ == "__main__":
    main()
