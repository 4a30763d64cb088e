"""The floor under the pre-trained vision model benchmark: the success of a policy that does nothing.

A behaviour-cloning figure means something only above what zero actions already score on the same episodes (a
task whose reset leaves it half done would show success without any control). This runs the benchmark's
evaluation (learner.benchmark.closed_loop.EvalSettings: its episodes, seeds and early end at success) with zero
actions and no rendering, task by task.

    python bench/null_policy.py [--tasks FrankaReach,...]

Prints one line per task and one JSON line of the figures.
"""

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.machine import cpu_description  # noqa: E402
from learner.benchmark.closed_loop import EvalSettings  # noqa: E402
from learner.rl.evaluate import evaluate  # noqa: E402
from sim import TASKS, EnvConfig, make_vec_env  # noqa: E402


def zero_action_success(task: str, settings: EvalSettings) -> dict:
    env = make_vec_env(
        EnvConfig(task=task, num_envs=settings.episodes, image_size=0, seed=settings.seed, end_on_success=True)
    )
    try:
        result = evaluate(
            env, lambda obs: np.zeros((env.num_envs, env.action_dim), np.float32), settings.episodes, settings.seed
        )
    finally:
        env.close()
    return {
        "task": task,
        "episodes": result.num_episodes,
        "success": result.success_rate,
        "mean_length": result.mean_length,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default=",".join(TASKS), help="comma-separated")
    args = parser.parse_args()
    settings = EvalSettings()
    rows = []
    for task in args.tasks.split(","):
        started = time.perf_counter()
        row = zero_action_success(task, settings)
        row["seconds"] = round(time.perf_counter() - started, 1)
        print(f"{task}: zero actions succeed in {row['success']:.2f} of {row['episodes']} episodes", flush=True)
        rows.append(row)
    print(json.dumps({"cpu": cpu_description(), "evaluation": asdict(settings), "tasks": rows}))


if __name__ == "__main__":
    main()
