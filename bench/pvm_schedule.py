"""Does a coarser evaluation schedule pick the same best checkpoint success as the protocol's every 1,000 steps?

The pre-trained vision model benchmark evaluates 5 checkpoints per run (every 4,000 of 20,000 BC steps) instead of
VC-1's 20, to cut the table's cost. A run made with `precontrol-bench-pvm --eval-every 1000` holds both schedules
at once: the coarse schedule's checkpoints are a subset of its evaluations, on the same seeded episodes. For each
such run this reads the best success over every evaluation and over the coarse subset alone, and says whether the
coarse best lies inside the fine best's Wilson 95% interval.

    python bench/pvm_schedule.py RESULTS_DIR [--coarse-every 4000]

Prints one line per run and one JSON line of the figures.
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.machine import cpu_description  # noqa: E402


def best(curve: list[dict]) -> dict:
    """The first evaluation with the highest success (VC-1's best checkpoint, as train_bc picks it)."""
    return max(curve, key=lambda c: (c["success"], -c["step"]))


def compare(run: dict, coarse_every: int) -> dict:
    curve = run["curve"]
    fine = best(curve)
    coarse_curve = [c for c in curve if c["step"] % coarse_every == 0]
    if not coarse_curve:
        raise ValueError(f"run {run['cell']} has no evaluation at a multiple of {coarse_every} steps")
    coarse = best(coarse_curve)
    low, high = fine["ci95"]
    return {
        **run["cell"],
        "evaluations": len(curve),
        "fine_best": fine["success"],
        "fine_best_step": fine["step"],
        "fine_ci95": [low, high],
        "coarse_best": coarse["success"],
        "coarse_best_step": coarse["step"],
        "coarse_within_ci": low <= coarse["success"] <= high,
        "coarse_env_steps_fraction": round(
            sum(c["env_steps"] for c in coarse_curve) / max(1, sum(c["env_steps"] for c in curve)), 3
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results", type=Path, help="a precontrol-bench-pvm --out directory run at --eval-every 1000")
    parser.add_argument("--coarse-every", type=int, default=4000, help="BC steps between the coarse checkpoints")
    args = parser.parse_args()
    runs = json.loads((args.results / "results.json").read_text())["runs"]
    # Runs evaluated on the coarse schedule itself have nothing to compare.
    finer = [r for r in runs if any(c["step"] % args.coarse_every for c in r["curve"])]
    rows = [compare(r, args.coarse_every) for r in finer]
    for r in rows:
        print(
            f"{r['task']} {r['encoder']} {r['pooling']} seed {r['seed']}: every 1,000 steps best "
            f"{r['fine_best']:.2f} at {r['fine_best_step']} (95% CI {r['fine_ci95'][0]:.2f}-{r['fine_ci95'][1]:.2f}); "
            f"every {args.coarse_every} best {r['coarse_best']:.2f} at {r['coarse_best_step']}: "
            f"{'inside' if r['coarse_within_ci'] else 'OUTSIDE'} the interval"
        )
    print(
        json.dumps(
            {
                "cpu": cpu_description(),
                "coarse_every": args.coarse_every,
                "runs": len(rows),
                "coarse_within_ci": sum(r["coarse_within_ci"] for r in rows),
                "cells": rows,
            }
        )
    )


if __name__ == "__main__":
    main()
