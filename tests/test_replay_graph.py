"""A recorded pixel run replayed into a fresh encoder and actor reproduces the recorded actions exactly.

The run (real supervisor, sim node rendering 64x64, the shipped MAE encoder, a deterministic actor, the
recorder on every topic) holds one policy version throughout. `precontrol-bag play` then republishes the
run's latched policy weights, and after them its images and env steps (the joint states the actor consumes,
as proprio), into a fresh encoder node and actor node of the same configuration, started alone with --only; their
actions, recorded by a fresh recorder, must equal the original run's byte for byte, step for step.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from precontrol_interfaces.msg import ActionBatch
from rclpy.serialization import deserialize_message
from ros_helpers import REPO, start_supervisor, stop_process, wait_for
from test_graph import diagnostics, small_graph

from bag.reader import BagReader

STEPS = 30
PLAYED = ["/sim0/images", "/sim0/env_step"]


def recorded_actions(bag: Path) -> dict[int, tuple[int, bytes]]:
    """sequence -> (policy version, the actions' float32 bytes) of the first ActionBatch answering it."""
    actions = {}
    for m in BagReader(bag).messages(["/sim0/actions"]):
        msg = deserialize_message(m.data, ActionBatch)
        actions.setdefault(msg.sequence, (msg.policy_version, bytes(msg.actions.tobytes())))
    return actions


def log_says(path: Path, text: str) -> bool:
    return path.exists() and text in path.read_text(errors="replace")


@pytest.mark.timeout(420)
def test_replayed_images_and_steps_reproduce_the_recorded_actions(tmp_path):
    run_dir, replay_dir = tmp_path / "run", tmp_path / "replay"
    config = small_graph(
        tmp_path,
        total_steps=10**6,
        obs_kind="pixels",
        image_size=64,
        encoder="default",
        num_sim_nodes=1,
        envs_per_sim_node=2,
    )
    data = json.loads(config.read_text())
    data["learner"].update(samples_per_update=10**6, eval_episodes=0)  # never updates: version 0 acts throughout
    data["parameters"]["actor"]["deterministic"] = True
    config.write_text(json.dumps(data))

    supervisor = start_supervisor(config, run_dir)

    def applied():
        return (run_dir / "metrics/diagnostics/sim0_sim.json").exists() and diagnostics(run_dir, "sim0_sim").get(
            "counters/actions_applied", 0
        ) >= STEPS

    assert wait_for(applied, timeout=180), finish_now(supervisor)
    finish_now(supervisor)
    recorded = recorded_actions(run_dir / "bag")
    assert len(recorded) >= STEPS and {v for v, _ in recorded.values()} == {0}, sorted(recorded)

    # The replay records the actions alone, so that the player's subscribers are the encoder and the actor.
    data["parameters"]["recorder"] = {
        "all_topics": False,
        "topics": ["/sim0/actions:precontrol_interfaces/msg/ActionBatch"],
    }
    replay_config = tmp_path / "replay.json"
    replay_config.write_text(json.dumps(data))
    env = {k: v for k, v in os.environ.items() if k != "_ROS_WHEELS_BOOTSTRAP_COMPLETE"}
    replay = start_supervisor(
        replay_config,
        replay_dir,
        "--only",
        "encoder",
        "actor",
        "recorder",
        "--set",
        f"weights_key_file={run_dir / 'weights.key'}",
        f"run_id={(run_dir / 'run_id').read_text().strip()}",
        env=env,
    )

    def ready():
        return (
            log_says(replay_dir / "logs/actor0.log", "waiting for policy weights")
            and log_says(replay_dir / "logs/encoder.log", "serving")
            and log_says(replay_dir / "logs/recorder.log", "recording")
        )

    assert wait_for(ready, timeout=120), finish_now(replay)
    # The weights first: the run's recorder found their latched topic by graph polling and logged them when
    # they reached it, which can be after the steps the actor answered with them (it was once, by 1.1 s, and
    # the replay then left 36 steps unanswered). Fast: they are one message.
    player = [sys.executable, "-m", "bag.cli", "play", str(run_dir / "bag"), "--wait-for-subscribers", "--delay", "1"]
    weights = subprocess.run(
        [*player, "--rate", "100", "--topics", "/precontrol/policy_weights"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert weights.returncode == 0, weights.stderr
    assert wait_for(lambda: log_says(replay_dir / "logs/actor0.log", "received; acting"), timeout=30), weights.stderr
    # Half speed: each step's images reach the encoder as one batch, as in the run (lock step), so the
    # batched forward pass has the same shape and gives the same bits. The player waits until the encoder and
    # the actor have matched its publishers, then 1 s more for their side of the match.
    play = subprocess.run(
        [*player, "--rate", "0.5", "--topics", *PLAYED], cwd=REPO, env=env, capture_output=True, text=True, timeout=240
    )
    assert play.returncode == 0, play.stderr
    time.sleep(2.0)
    finish_now(replay)

    replayed = recorded_actions(replay_dir / "bag")
    # The run may have stopped between recording a step and its actions: the replay answers that one too.
    assert sorted(replayed)[: len(recorded)] == sorted(recorded) and len(replayed) <= len(recorded) + 1
    mismatched = [s for s in recorded if replayed[s] != recorded[s]]
    assert not mismatched, f"{len(mismatched)} of {len(recorded)} steps got other actions: {mismatched[:10]}"
    actor = diagnostics(replay_dir, "actor0")
    # A step the sim re-sent while waiting for the first policy is in the bag twice; its second frame is stale.
    resent = diagnostics(run_dir, "sim0_sim").get("counters/steps_resent", 0)
    assert actor.get("counters/stale_frames", 0) <= resent and actor.get("counters/weights_rejected", 0) == 0


def finish_now(supervisor: subprocess.Popen) -> str:
    """Stops the run (SIGINT) -> its output; one that had to be killed fails the test."""
    returncode, output = stop_process(supervisor, timeout=60)
    assert returncode != -signal.SIGKILL, output
    return output
