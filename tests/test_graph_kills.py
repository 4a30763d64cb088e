"""kill -9 of each role in the middle of a small graph run under the supervisor, in real processes over real DDS:
the supervisor restarts the role and the run finishes (the learner exits 0 after training on all of its budget,
eval.json written). One sim node with one actor, so that every role but the recorder is on the run's path:
nothing trains while the killed role is away. The sim, actor, recorder and learner (before and after its first
checkpoint, and in its final evaluation) are killed in an oracle FrankaReach run, the encoder in a tiny pixel run
(64 px, 2 envs, random encoder)."""

import json
import os
import signal
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from ros_helpers import start_supervisor, stop_process, supervisor_events, wait_exit, wait_for
from test_graph import diagnostics, rows, small_graph

from bag.reader import BagReader
from nodes.learner_node import read_published_version

UPDATES = 12
"""PPO updates of each run: enough that a kill after the first lands mid-run."""
HORIZON = 8
"""small_graph's actor horizon."""


def one_sim_graph(tmp_path: Path, envs: int = 4, updates: int = UPDATES, **overrides) -> Path:
    """small_graph with one sim node of `envs` envs and its actor, synchronous (an update per chunk: the actor waits
    for the policy made from it), UPDATES updates, and a sim that sends a step again after 1 s without actions (a
    restarted actor or encoder picks it up)."""
    samples_per_update = envs * HORIZON
    config = small_graph(
        tmp_path, total_steps=updates * samples_per_update, num_sim_nodes=1, envs_per_sim_node=envs, **overrides
    )
    data = json.loads(config.read_text())
    data["learner"]["samples_per_update"] = samples_per_update
    assert data["parameters"]["actor"]["horizon"] == HORIZON
    data["parameters"]["actor"]["chunks_per_version"] = 1
    data["parameters"]["sim"]["step_timeout_s"] = 1.0
    config.write_text(json.dumps(data))
    return config


def starts(run_dir: Path, process: str) -> list[dict]:
    return [e for e in supervisor_events(run_dir) if e["event"] == "start" and e["process"] == process]


@dataclass
class Kill:
    process: str
    """The supervised process to kill."""
    ready: Callable[[], bool]
    """When to kill."""
    killed: Callable[[], None] = lambda: None
    """Called right after the kill (to look at what the killed process left)."""


def kill_mid_run(config: Path, run_dir: Path, *kills: Kill) -> dict[str, float]:
    """Runs the graph and SIGKILLs each of `kills` in turn, each time once the supervisor restarted the one
    before; waits for the run to finish -> process: when it was last restarted (time.time()). Fails unless each
    kill was restarted, nothing else ended but the learner with 0 (the others stopped at the end), and the
    learner trained on its whole budget and evaluated."""
    supervisor = start_supervisor(config, run_dir)
    try:
        for k, kill in enumerate(kills, start=1):
            assert wait_for(kill.ready, 120), f"not ready to kill {kill.process} (kill {k})"
            started = len(starts(run_dir, kill.process))
            os.kill(starts(run_dir, kill.process)[-1]["pid"], signal.SIGKILL)
            kill.killed()
            restarted = wait_for(lambda p=kill.process, n=started + 1: len(starts(run_dir, p)) == n, 30)
            assert restarted, f"{kill.process} was not restarted"
        output = wait_exit(supervisor, timeout=180)
    finally:
        if supervisor.poll() is None:
            stop_process(supervisor, timeout=60)
    assert supervisor.returncode == 0 and "exit learner returncode=0" in output, output[-5000:]
    events = supervisor_events(run_dir)
    exits = [(e["process"], e["returncode"]) for e in events if e["event"] == "exit"]
    assert exits == [(kill.process, -signal.SIGKILL) for kill in kills] + [("learner", 0)], exits
    learner = json.loads(config.read_text())["learner"]
    final = json.loads((run_dir / "eval.json").read_text())["final (deterministic)"]
    assert final["env_steps"] == learner["total_steps"], final
    assert final["iterations"] == learner["total_steps"] // learner["samples_per_update"], final
    return {kill.process: starts(run_dir, kill.process)[-1]["time"] for kill in kills}


def diagnostics_since(run_dir: Path, source: str, when: float) -> dict | None:
    """The diagnostics of `source` if they were written after `when` (by the restarted process), else None."""
    written = (run_dir / "metrics" / "diagnostics" / f"{source}.json").stat().st_mtime > when
    return diagnostics(run_dir, source) if written else None


def written_after(run_dir: Path, source: str, when: float) -> dict:
    """The diagnostics of `source`, asserted written after `when` (by the restarted process)."""
    figures = diagnostics_since(run_dir, source, when)
    assert figures is not None, f"{source} wrote no diagnostics after its restart"
    return figures


def trained(run_dir: Path) -> bool:
    return len(rows(run_dir)) >= 1


@pytest.mark.timeout(240)
def test_killed_sim_node_then_actor_are_restarted_and_the_run_finishes(tmp_path):
    run_dir = tmp_path / "run"
    config = one_sim_graph(tmp_path, recorder=False)

    def restarted_sim_stepped_a_chunk() -> bool:
        figures = diagnostics_since(run_dir, "sim0_sim", starts(run_dir, "sim0")[-1]["time"])
        return figures is not None and figures.get("counters/actions_applied", 0) > HORIZON

    restarted_at = kill_mid_run(
        config, run_dir, Kill("sim0", lambda: trained(run_dir)), Kill("actor0", restarted_sim_stepped_a_chunk)
    )
    assert written_after(run_dir, "sim0_sim", restarted_at["sim0"])["counters/actions_applied"] > 0
    # The new actor took the newest weights (transient local) and its chunks trained the rest of the run.
    actor = written_after(run_dir, "actor0", restarted_at["actor0"])
    assert actor["counters/chunks_sent"] >= 1 and actor.get("counters/weights_rejected", 0) == 0, actor


@pytest.mark.timeout(240)
def test_killed_recorder_is_restarted_and_both_bags_are_readable(tmp_path):
    run_dir = tmp_path / "run"

    def recording() -> bool:
        return trained(run_dir) and any(p.stat().st_size > 0 for p in (run_dir / "bag").glob("*.mcap"))

    # Off the training path, the run does not wait for the new recorder: enough updates that it starts recording.
    kill_mid_run(one_sim_graph(tmp_path, updates=8 * UPDATES), run_dir, Kill("recorder", recording))
    # The killed recorder's bag keeps what it had written; the restarted one records into a bag of its own.
    killed, restarted = BagReader(run_dir / "bag").message_counts(), BagReader(run_dir / "bag_1").message_counts()
    assert sum(killed.values()) > 0 and restarted.get("/sim0/env_step", 0) > 0, (killed, restarted)


@pytest.mark.timeout(300)
def test_learner_killed_before_and_after_its_first_checkpoint_and_in_its_evaluation_finishes_the_run(tmp_path):
    run_dir = tmp_path / "run"
    checkpoints = run_dir / "checkpoints"
    config = one_sim_graph(tmp_path, recorder=False)
    data = json.loads(config.read_text())
    data["learner"]["checkpoint_every"] = CHECKPOINT_EVERY = 4
    config.write_text(json.dumps(data))
    left: list[tuple[int, int | None]] = []
    """What each killed learner left: its newest checkpoint's iteration (0: none) and the last version published."""

    def killed() -> None:
        iterations = [int(p.stem.split("_")[1]) for p in checkpoints.glob("iter_*.json")]
        left.append((max(iterations, default=0), read_published_version(checkpoints / "published_version.json")))

    def evaluating() -> bool:
        return "final evaluation:" in (run_dir / "logs" / "learner.log").read_text()

    before_checkpoint = Kill("learner", lambda: trained(run_dir), killed)
    after_checkpoint = Kill("learner", lambda: any(checkpoints.glob("iter_*.json")), killed)
    kill_mid_run(config, run_dir, before_checkpoint, after_checkpoint, Kill("learner", evaluating, killed))
    (none, first_version), (checkpointed, second_version), (last, _) = left
    assert none == 0 and checkpointed == CHECKPOINT_EVERY and last == UPDATES, left
    metrics = rows(run_dir)
    second = [r for r in metrics if first_version < r["version"] <= second_version]
    third = [r for r in metrics if r["version"] > second_version]
    # The second learner had no checkpoint: it started over, after every version the first one published (its
    # first weights, then its first update) ...
    assert second[0]["iteration"] == 1 and second[0]["version"] == first_version + 2, second
    # ... the third went on from the second's checkpoint, past its versions, and trained the rest of the budget ...
    assert [r["iteration"] for r in third] == list(range(checkpointed + 1, UPDATES + 1)), third
    assert third[0]["version"] > second_version + 1
    # ... and the fourth found the final checkpoint and only evaluated (kill_mid_run: eval.json, 12 iterations).
    assert metrics[-1] == third[-1]
    assert diagnostics(run_dir, "actor0")["gauges/policy_version"] >= third[-1]["version"]


@pytest.mark.timeout(300)
def test_killed_encoder_is_restarted_and_the_pixel_run_finishes(tmp_path):
    run_dir = tmp_path / "run"
    config = one_sim_graph(tmp_path, envs=2, obs_kind="pixels", image_size=64, encoder="random", recorder=False)
    data = json.loads(config.read_text())
    data["learner"]["eval_episodes"] = 0
    data["parameters"]["encoder"] = {"diagnostics_period_s": 1.0}
    config.write_text(json.dumps(data))
    restarted_at = kill_mid_run(config, run_dir, Kill("encoder", lambda: trained(run_dir)))
    assert written_after(run_dir, "encoder", restarted_at["encoder"])["counters/images_encoded"] > 0
