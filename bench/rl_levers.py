"""Sample-efficiency levers for PPO from pixels, each against today's configuration at the same seeds and budget.

Every (lever, seed) run is `precontrol-train` on the main job's shape (FrankaReach from pixels, the shipped
frozen MAE, 32 envs x 32 steps = 1024 samples per update, MVP's PPO settings) with the lever's flags added, and a
deterministic evaluation every --eval-every env steps. Runs go --parallel at a time, so that runs compared with
each other share the machine's load; a run that was stopped resumes from its last checkpoint when the command is
run again, and a finished one is kept. After each run: table.md (success at the --report steps, mean and every
seed), results.json and success.png (evaluated success against env steps, one line per run) in --out.

    .venv/bin/python bench/rl_levers.py --out runs/rl-levers [--levers baseline map] [--seeds 0 1 2]

Prints one JSON line: per lever, the mean success at each reported step and the ratio to the baseline's.
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from learner.metrics import format_duration, logged, read_metrics  # noqa: E402
from learner.rl.checkpoint import latest_checkpoint  # noqa: E402

ASYMMETRIC = ["--asymmetric-critic"]
PREDICT = ["--predict-state"]
KEYPOINTS = ["--pooling", "keypoints"]
LR_3E4_STD_03 = ["--learning-rate", "3e-4", "--init-std", "0.3"]
LEVERS = {
    "baseline": [],
    "map": ["--pooling", "map"],
    "reward-scale-0.05": ["--reward-scale", "0.05"],
    "lr-3e-4": ["--learning-rate", "3e-4"],
    "lr-1e-4": ["--learning-rate", "1e-4"],
    "map-lr-3e-4": ["--pooling", "map", "--learning-rate", "3e-4"],
    "map-lr-1e-4": ["--pooling", "map", "--learning-rate", "1e-4"],
    "std-0.3": ["--init-std", "0.3"],
    "lr-3e-4-std-0.3": [*LR_3E4_STD_03],
    "lr-1e-4-std-0.3": ["--learning-rate", "1e-4", "--init-std", "0.3"],
    "map-std-0.3": ["--pooling", "map", "--init-std", "0.3"],
    "keypoints-lr-3e-4-std-0.3": [*KEYPOINTS, *LR_3E4_STD_03],
    "keypoints-lr-1e-4-std-0.3": [*KEYPOINTS, "--learning-rate", "1e-4", "--init-std", "0.3"],
    "asym-lr-3e-4-std-0.3": [*ASYMMETRIC, *LR_3E4_STD_03],
    "asym-keypoints-lr-3e-4-std-0.3": [*ASYMMETRIC, *KEYPOINTS, *LR_3E4_STD_03],
    "asym-predict-lr-3e-4-std-0.3": [*ASYMMETRIC, *PREDICT, *LR_3E4_STD_03],
    "asym-predict-keypoints-lr-3e-4-std-0.3": [*ASYMMETRIC, *PREDICT, *KEYPOINTS, *LR_3E4_STD_03],
    "oracle": ["--obs-kind", "oracle"],
    "oracle-lr-1e-4": ["--obs-kind", "oracle", "--learning-rate", "1e-4"],
    "oracle-std-0.3": ["--obs-kind", "oracle", "--init-std", "0.3"],
}
"""Lever name -> precontrol-train flags added to the shared ones (a repeated flag's last value wins); "baseline" is
today's configuration. The asym levers' critic sees the oracle state (training only; the actor sees pixels); with
"predict" the actor's input encoding also learns to predict that state (an auxiliary loss).
The oracle levers see the state vector instead of pixels: PPO's own speed on the task,
without the encoder, at the same budget and batch shape."""
SHARED = [
    "--task", "FrankaReach", "--obs-kind", "pixels", "--encoder", "default",
    "--num-envs", "32", "--horizon", "32", "--torch-threads", "1", "--update-threads", "1",
    "--checkpoint-every", "25",
]  # fmt: skip


def run_dir(out: Path, lever: str, seed: int) -> Path:
    return out / "runs" / f"{lever}-seed{seed}"


def train_command(args, lever: str, seed: int) -> list[str]:
    directory = run_dir(args.out, lever, seed)
    resume = latest_checkpoint(directory)
    if resume is not None:
        return [sys.executable, "-m", "learner.rl.train", "--resume", str(resume)]
    iterations_per_eval = max(1, args.eval_every // 1024)
    return [
        sys.executable, "-m", "learner.rl.train", *SHARED, *LEVERS[lever],
        "--seed", str(seed), "--num-workers", str(args.workers), "--total-steps", str(args.steps),
        "--eval-every", str(iterations_per_eval), "--eval-episodes", str(args.eval_episodes),
        "--eval-envs", str(args.eval_envs), "--run-dir", str(directory),
    ]  # fmt: skip


def evaluations(directory: Path) -> list[tuple[int, float]]:
    """(env steps, deterministic success) of a run's periodic evaluations so far."""
    path = directory / "metrics.jsonl"
    if not path.is_file():
        return []
    rows = read_metrics(path)
    return [(r["global_step"], r["eval/success_rate"]) for r in rows if logged(r.get("eval/success_rate"))]


def training_returns(directory: Path, window: int = 20) -> list[tuple[int, float]]:
    """(env steps, mean training-episode return over the last `window` updates that had episodes)."""
    path = directory / "metrics.jsonl"
    if not path.is_file():
        return []
    rows = [r for r in read_metrics(path) if logged(r.get("charts/episodic_return"))]
    return [
        (rows[i]["global_step"], sum(r["charts/episodic_return"] for r in rows[i - window + 1 : i + 1]) / window)
        for i in range(window - 1, len(rows))
    ]


def success_at(points: list[tuple[int, float]], step: int) -> float | None:
    """The evaluation nearest to `step` at or after it, within 5% of it; None if the run has none yet."""
    later = [(s, v) for s, v in points if step <= s <= step * 1.05]
    return later[0][1] if later else None


def observations(levers: list[str]) -> str:
    """What the compared runs see, for titles: pixels, oracle state, or both."""
    kinds = {"oracle state" if "oracle" in LEVERS[lever] else "pixels" for lever in levers}
    return " and ".join(sorted(kinds, reverse=True))


def summarise(args) -> dict:
    title = f"FrankaReach from {observations(args.levers)}"
    table = {}
    for lever in args.levers:
        per_seed = {seed: evaluations(run_dir(args.out, lever, seed)) for seed in args.seeds}
        table[lever] = {
            step: {seed: success_at(points, step) for seed, points in per_seed.items()} for step in args.report
        }
    lines = [
        f"{title}, one-process trainer: deterministic success ({args.eval_episodes} episodes) at env "
        "steps, mean over seeds (each seed's in brackets; - not reached yet).",
        "",
        "| lever | " + " | ".join(f"{s / 1e6:g}M" for s in args.report) + " |",
        "|---|" + "---|" * len(args.report),
    ]
    summary: dict = {}
    for lever, by_step in table.items():
        cells = []
        for step, by_seed in by_step.items():
            values = [v for v in by_seed.values() if v is not None]
            mean = sum(values) / len(values) if values else None
            summary.setdefault(lever, {})[str(step)] = mean
            seeds = ", ".join("-" if v is None else f"{v:.2f}" for v in by_seed.values())
            cells.append("-" if mean is None else f"{mean:.2f} ({seeds})")
        lines.append(f"| {lever} | " + " | ".join(cells) + " |")
    (args.out / "table.md").write_text("\n".join(lines) + "\n")
    (args.out / "results.json").write_text(json.dumps({"table": summary, "args": vars(args)}, indent=1, default=str))
    fig, (ax, ax_return) = plt.subplots(1, 2, figsize=(12, 4))
    for i, lever in enumerate(args.levers):
        for seed in args.seeds:
            directory = run_dir(args.out, lever, seed)
            label = lever if seed == args.seeds[0] else None
            points = evaluations(directory)
            if points:
                ax.plot(*zip(*points, strict=True), "o-", color=f"C{i}", label=label, alpha=0.8)
            returns = training_returns(directory)
            if returns:
                ax_return.plot(*zip(*returns, strict=True), color=f"C{i}", label=label, alpha=0.8)
    ax.set(xlabel="env steps", ylabel="deterministic success", ylim=(-0.02, 1.02), title=title)
    ax_return.set(xlabel="env steps", ylabel="training-episode return (mean of 20 updates)", title="return")
    for axis in (ax, ax_return):
        axis.grid(alpha=0.3)
        if axis.get_legend_handles_labels()[0]:
            axis.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(args.out / "success.png", dpi=100)
    plt.close(fig)
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/rl-levers"))
    parser.add_argument("--levers", nargs="+", default=list(LEVERS), choices=list(LEVERS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--steps", type=int, default=1_000_000, help="env-step budget of every run")
    parser.add_argument("--eval-every", type=int, default=102_400, help="env steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=25)
    parser.add_argument("--eval-envs", type=int, default=25)
    parser.add_argument("--report", nargs="+", type=int, default=[500_000, 1_000_000, 2_000_000])
    parser.add_argument("--parallel", type=int, default=2, help="runs at a time")
    parser.add_argument("--workers", type=int, default=1, help="sim worker processes per run")
    parser.add_argument("--summary-only", action="store_true", help="write the table of the runs so far, run none")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.summary_only:
        print(json.dumps({"success": summarise(args)}))
        return
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", PYTHONPATH=str(ROOT))
    # Seed by seed, so that the levers of one seed are done before the next seed starts.
    pending = [(lever, seed) for seed in args.seeds for lever in args.levers]
    pending = [(lever, seed) for lever, seed in pending if not (run_dir(args.out, lever, seed) / "eval.json").is_file()]
    started = time.monotonic()
    running: list[tuple[str, int, subprocess.Popen]] = []
    total = len(pending)
    next_summary = time.monotonic() + 300
    while pending or running:
        while pending and len(running) < args.parallel:
            lever, seed = pending.pop(0)
            directory = run_dir(args.out, lever, seed)
            directory.mkdir(parents=True, exist_ok=True)
            with open(directory / "train.log", "a") as log:
                process = subprocess.Popen(
                    train_command(args, lever, seed), cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT
                )
            running.append((lever, seed, process))
            print(f"[levers] started {lever} seed {seed}", file=sys.stderr, flush=True)
        time.sleep(10)
        if time.monotonic() >= next_summary:  # the table and figure as the evaluations come in
            summarise(args)
            next_summary = time.monotonic() + 300
        for item in list(running):
            lever, seed, process = item
            if process.poll() is not None:
                running.remove(item)
                done = total - len(pending) - len(running)
                elapsed = time.monotonic() - started
                eta = elapsed / done * (total - done) if done else float("inf")
                print(
                    f"[levers] {lever} seed {seed} ended (exit {process.returncode}); {done}/{total} runs, "
                    f"{format_duration(elapsed)} so far, ETA {format_duration(eta)}",
                    file=sys.stderr,
                    flush=True,
                )
                summarise(args)
    summary = summarise(args)
    baseline = summary.get("baseline", {})
    ratios = {
        lever: {
            step: (value / baseline[step]) if value is not None and baseline.get(step) else None
            for step, value in by_step.items()
        }
        for lever, by_step in summary.items()
    }
    print(json.dumps({"success": summary, "ratio_to_baseline": ratios}))


if __name__ == "__main__":
    main()
