"""Fault injection with real processes: kill -9 of each role in the middle of a graph run, under the supervisor.

    .venv/bin/python bench/fault_injection.py                       # every case, oracle FrankaReach, 300k steps
    .venv/bin/python bench/fault_injection.py --cases undisturbed sim --total-steps 100000
    .venv/bin/python bench/fault_injection.py --init-std 0.3 --total-steps 150000   # converged oracle runs

Cases: `undisturbed` (the reference, one run per --seeds), `sim`, `actor`, `recorder`, `learner_early` (killed
before its first checkpoint), `learner` (killed after it), all on deploy/configs/oracle_reach.json; `encoder`
and `undisturbed_pixels` on deploy/configs/pixels_reach.json with --pixel-total-steps (oracle runs have no
encoder). A process is killed once the learner has trained on --kill-at of the budget (learner_early: after
its first update). Each run must finish its budget (the learner exits 0 after its final evaluation) with a
success rate within 5 points of the undisturbed run of the same kind.

Per case: whether it finished, final success rate and its difference from the undisturbed mean and from the
undisturbed run of the same seed (where --seeds has it; --kill-seeds runs the kills on other seeds), the time
from the kill to the killed process's restart (`restart_s`) and to the learner's next metrics row trained on new
samples after the restart (`recover_s`), and wall time. Prints one JSON line; --out DIR keeps the runs.
"""

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.machine import cpu_description  # noqa: E402
from bench.supervised import read_jsonl, start_supervisor, supervisor_events  # noqa: E402

ORACLE_CASES = ("undisturbed", "sim", "actor", "recorder", "learner_early", "learner")
PIXEL_CASES = ("undisturbed_pixels", "encoder")
KILLED = {
    "sim": "sim0",
    "actor": "actor0",
    "recorder": "recorder",
    "learner_early": "learner",
    "learner": "learner",
    "encoder": "encoder",
}
"""case -> the process it kills"""


def learner_rows(run_dir: Path) -> list[dict]:
    return read_jsonl(run_dir / "metrics" / "metrics.jsonl")


def starts(run_dir: Path, process: str) -> list[dict]:
    return [e for e in supervisor_events(run_dir) if e["event"] == "start" and e.get("process") == process]


def run_case(case: str, config: dict, run_dir: Path, kill_at: float, timeout_s: float) -> dict:
    started = time.monotonic()
    supervisor = start_supervisor(config, run_dir)
    total = config["learner"]["total_steps"]
    result: dict = {"case": case}
    process = KILLED.get(case)
    try:
        if process is not None:

            def ready() -> bool:
                rows = learner_rows(run_dir)
                if case == "learner_early":
                    return bool(rows)
                checkpointed = case != "learner" or any((run_dir / "checkpoints").glob("iter_*.json"))
                return bool(rows) and rows[-1]["global_step"] >= kill_at * total and checkpointed

            while not ready():
                if supervisor.poll() is not None or time.monotonic() - started > timeout_s:
                    raise RuntimeError(f"{case}: the run ended or stalled before the kill")
                time.sleep(0.2)
            step_at_kill = learner_rows(run_dir)[-1]["global_step"]
            result["checkpoints_at_kill"] = len(list((run_dir / "checkpoints").glob("iter_*.json")))
            os.kill(starts(run_dir, process)[-1]["pid"], signal.SIGKILL)
            killed = time.time()
            result["killed_at_step"] = step_at_kill
            while len(starts(run_dir, process)) < 2:
                if supervisor.poll() is not None or time.monotonic() - started > timeout_s:
                    raise RuntimeError(f"{case}: {process} was not restarted")
                time.sleep(0.05)
            restarted = starts(run_dir, process)[-1]["time"]
            result["restart_s"] = round(restarted - killed, 2)
            # Recovered: the learner writes a row trained on samples collected after the restart.
            while not [r for r in learner_rows(run_dir) if r["global_step"] > step_at_kill]:
                if supervisor.poll() is not None or time.monotonic() - started > timeout_s:
                    break
                time.sleep(0.05)
            result["recover_s"] = round(time.time() - killed, 2)
        supervisor.wait(timeout=max(1.0, timeout_s - (time.monotonic() - started)))
    except (RuntimeError, subprocess.TimeoutExpired) as error:
        result["error"] = str(error)
        supervisor.send_signal(signal.SIGINT)
        supervisor.wait(timeout=60)
    result["wall_s"] = round(time.monotonic() - started, 1)
    exits = [e for e in supervisor_events(run_dir) if e["event"] == "exit" and e["process"] == "learner"]
    result["finished"] = bool(exits) and exits[-1]["returncode"] == 0 and supervisor.returncode == 0
    eval_path = run_dir / "eval.json"
    if eval_path.exists():
        final = json.loads(eval_path.read_text())["final (deterministic)"]
        result["env_steps"], result["success_rate"] = final["env_steps"], final.get("success_rate")
    result["restarts"] = sum(1 for e in supervisor_events(run_dir) if e["event"] == "restart_scheduled")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", default=[*ORACLE_CASES, *PIXEL_CASES])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="seeds of the undisturbed runs")
    parser.add_argument(
        "--kill-seeds", type=int, nargs="+", help="seeds of the runs with a kill (default: the first of --seeds)"
    )
    parser.add_argument("--total-steps", type=int, default=300_000, help="oracle runs' budget")
    parser.add_argument("--pixel-total-steps", type=int, default=30_000, help="pixel runs' budget")
    parser.add_argument(
        "--init-std",
        type=float,
        help="the policy's initial action std in every run (default: the configs'); 0.3 makes the oracle runs "
        "converge within the budget, so that a kill's cost is not lost in the undisturbed runs' spread",
    )
    parser.add_argument("--kill-at", type=float, default=0.5, help="fraction of the budget trained when killed")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds one run may take")
    parser.add_argument("--out", type=Path, help="keep the run directories here (default: a temporary one)")
    parser.add_argument(
        "--domain-id",
        type=int,
        help="ROS_DOMAIN_ID of every run (default: random 1-101); pick one apart from "
        "another graph running on this machine",
    )
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="fault-injection-"))
    out.mkdir(parents=True, exist_ok=True)
    domain = args.domain_id if args.domain_id is not None else random.randint(1, 101)
    results = []
    for case in args.cases:
        pixels = case in PIXEL_CASES
        base = json.loads(
            (REPO / "deploy" / "configs" / ("pixels_reach.json" if pixels else "oracle_reach.json")).read_text()
        )
        base["learner"]["total_steps"] = args.pixel_total_steps if pixels else args.total_steps
        base.update(domain_id=domain, restart={"backoff_s": 0.5})
        if args.init_std is not None:
            base["init_std"] = args.init_std
        for seed in args.seeds if case.startswith("undisturbed") else args.kill_seeds or args.seeds[:1]:
            config = {**base, "seed": seed}
            result = run_case(case, config, out / f"{case}-seed{seed}", args.kill_at, args.timeout)
            result["seed"] = seed
            print(json.dumps(result), file=sys.stderr, flush=True)
            results.append(result)
    for kind, reference in (("oracle", "undisturbed"), ("pixels", "undisturbed_pixels")):
        reference_rates = [r["success_rate"] for r in results if r["case"] == reference and "success_rate" in r]
        if not reference_rates:
            continue
        mean = sum(reference_rates) / len(reference_rates)
        same_seed = {r["seed"]: r["success_rate"] for r in results if r["case"] == reference and "success_rate" in r}
        for r in results:
            if (r["case"] in PIXEL_CASES) == (kind == "pixels") and "success_rate" in r:
                r["success_minus_undisturbed"] = round(r["success_rate"] - mean, 3)
                r["within_5_points"] = abs(r["success_rate"] - mean) <= 0.05
                if r["seed"] in same_seed:  # the graph is not deterministic, but a seed's task draws are the same
                    r["success_minus_same_seed"] = round(r["success_rate"] - same_seed[r["seed"]], 3)
    settings = {"total_steps": args.total_steps, "pixel_total_steps": args.pixel_total_steps, "init_std": args.init_std}
    print(json.dumps({"bench": "fault_injection", "cpu": cpu_description(), **settings, "runs": results}))


if __name__ == "__main__":
    main()
