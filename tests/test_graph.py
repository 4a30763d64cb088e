"""The actor-learner graph in real processes over real DDS with real PyBullet (oracle FrankaReach, small):
it trains (versions increase, metrics and evaluation written) and every action answers the step it was computed
for. The graph's helpers (small_graph, rows, diagnostics) serve the other graph tests; kills are in
test_graph_kills.py."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from ros_helpers import REPO, start_supervisor, wait_exit

from learner.metrics import read_metrics


def small_graph(tmp_path: Path, total_steps: int, **overrides) -> Path:
    """Two sim nodes x 3 envs, chunks of 8 steps, an update per 96 samples (asynchronous actors)."""
    config = {
        "task": "FrankaReach",
        "obs_kind": "oracle",
        "num_sim_nodes": 2,
        "envs_per_sim_node": 3,
        "domain_id": int(os.environ["ROS_DOMAIN_ID"]),
        "stop_timeout_s": 5.0,
        "learner": {
            "total_steps": total_steps,
            "samples_per_update": 96,
            "num_minibatches": 2,
            "num_epochs": 2,
            "checkpoint_every": 2,
            "eval_episodes": 2,
            "eval_envs": 2,
        },
        "parameters": {
            "actor": {"horizon": 8, "diagnostics_period_s": 1.0},
            "sim": {"diagnostics_period_s": 1.0, "publish_views": False},
        },
        "restart": {"backoff_s": 0.5},
        **overrides,
    }
    path = tmp_path / "run.json"
    path.write_text(json.dumps(config))
    return path


def diagnostics(run_dir: Path, source: str) -> dict:
    return json.loads((run_dir / "metrics" / "diagnostics" / f"{source}.json").read_text())


def rows(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics" / "metrics.jsonl"
    return read_metrics(path) if path.exists() else []


def test_oracle_graph_trains_with_exact_pairing(tmp_path):
    """Synchronous PPO (each actor waits for the policy made from its chunk): policy lag 0."""
    run_dir = tmp_path / "run"
    config = small_graph(tmp_path, total_steps=240)
    data = json.loads(config.read_text())
    data["learner"]["samples_per_update"] = 48  # one chunk of each actor
    data["parameters"]["actor"]["chunks_per_version"] = 1
    config.write_text(json.dumps(data))
    output = wait_exit(start_supervisor(config, run_dir), timeout=180)
    assert "exit learner returncode=0" in output, output

    metrics = rows(run_dir)
    assert [r["version"] for r in metrics] == [1, 2, 3, 4, 5], output
    assert metrics[-1]["global_step"] == 240
    assert all(r["policy_lag/max"] == 0 for r in metrics)
    assert (run_dir / "metrics" / "metrics.csv").read_text().startswith("global_step,")
    assert (run_dir / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    final = json.loads((run_dir / "eval.json").read_text())["final (deterministic)"]
    assert final["episodes"] == 2 and final["env_steps"] == 240
    assert (run_dir / "checkpoints" / "iter_000005.safetensors").exists()
    assert any(p.suffix == ".mcap" for p in (run_dir / "bag").iterdir())
    # The learner node's checkpoints evaluate offline, as the one-process trainer's do.
    evaluated = subprocess.run(
        [
            sys.executable,
            "-m",
            "learner.rl.evaluate",
            str(run_dir / "checkpoints" / "iter_000005"),
            "--episodes",
            "2",
            "--num-envs",
            "2",
            "--num-workers",
            "1",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert evaluated.returncode == 0, evaluated.stderr
    result = json.loads(evaluated.stdout.strip().splitlines()[-1])
    # 2 envs x one episode each: at most 200 steps apiece, fewer when an arm contact ends one early.
    assert result["task"] == "FrankaReach" and result["num_episodes"] == 2 and 0 < result["env_steps"] <= 400
    # The saved final policy, on the run's evaluation seeds, does what the learner's final evaluation saw.
    assert (result["success_rate"], result["mean_length"]) == (final["success_rate"], final["mean_length"]), final
    assert result["mean_return"] == pytest.approx(final["mean_return"], rel=1e-4)

    for k in range(2):
        sim = diagnostics(run_dir, f"sim{k}_sim")
        assert sim["counters/actions_applied"] > 20
        assert sim.get("counters/action_mismatches", 0) == 0  # every action answered its own step
        actor = diagnostics(run_dir, f"actor{k}")
        assert actor["counters/chunks_sent"] >= 1 and actor["gauges/policy_version"] >= 4
        assert actor.get("counters/stale_frames", 0) == 0 and actor.get("counters/weights_rejected", 0) == 0
        assert not any(name.startswith("malformed/") for name in sim | actor)
    learner = diagnostics(run_dir, "learner")
    assert learner["counters/chunks_accepted"] == 10 and "counters/chunks_dropped_lag" not in learner
