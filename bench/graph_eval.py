"""Deterministic evaluation of a graph run's checkpoint (e.g. of a run stopped before its budget), as the
learner node's final evaluation does it: fresh envs seeded apart from training, the policy mean.

    nice -n 10 .venv/bin/python bench/graph_eval.py runs/<run> --episodes 50

Prints one JSON line: the run's newest checkpoint (or --checkpoint), its env steps, success rate, return.
"""
import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from learner.checkpoint import checkpoint_paths, load_policy  # noqa: E402
from learner.evaluate import evaluate  # noqa: E402
from learner.train import EVAL_SEED_OFFSET, PolicyObservation, deterministic_policy, make_sim_env  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--checkpoint", help="checkpoint stem (default: the newest in <run_dir>/checkpoints)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--envs", type=int, default=25)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    stem = Path(args.checkpoint) if args.checkpoint else sorted(
        (args.run_dir / "checkpoints").glob("iter_*.json"))[-1].with_suffix("")
    meta = json.loads(checkpoint_paths(stem)[1].read_text())
    learner = meta["trainer"]["learner_config"]
    policy = load_policy(stem)
    encoder = None
    if learner["obs_kind"] == "pixels":
        from learner.encoder import load_encoder
        encoder = load_encoder(learner["encoder"])
    env = make_sim_env(learner["task"], args.envs, learner["image_size"] if encoder else 0,
                       meta["ppo_config"]["seed"] + EVAL_SEED_OFFSET, args.workers)
    try:
        result = evaluate(env, deterministic_policy(policy, PolicyObservation(learner["obs_kind"], encoder)),
                          args.episodes)
    finally:
        env.close()
    print(json.dumps({"bench": "graph_eval", "checkpoint": str(stem), "task": learner["task"],
                      "obs_kind": learner["obs_kind"], "encoder": learner["encoder"],
                      "env_steps": meta["trainer"]["global_step"], "episodes": result.num_episodes,
                      "success_rate": result.success_rate, "mean_return": round(result.mean_return, 2)}))


if __name__ == "__main__":
    main()
