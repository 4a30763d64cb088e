"""A short real training run (deploy/configs/oracle_reach.json, tiny budget through the supervisor's --set) with
the recorder as deploy starts it by default: rosbags decodes every message of the bag, every recorded topic has
messages, and the recorded policy weights verify with the run's weights key (and with no other key)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader

from msgs_py.weights import WeightsRejected, verify_weights
from msgs_py.weights_key import run_scoped_key

REPO = Path(__file__).resolve().parents[1]
WEIGHTS = "/precontrol/policy_weights"


def test_recorded_training_run_decodes_and_weights_verify(tmp_path):
    run_dir = tmp_path / "run"
    learner = {
        "total_steps": 96,
        "samples_per_update": 48,
        "num_minibatches": 2,
        "num_epochs": 1,
        "checkpoint_every": 1,
        "eval_episodes": 1,
        "eval_envs": 1,
        "eval_workers": 1,
    }
    parameters = {"actor": {"horizon": 8, "chunks_per_version": 1}, "sim": {"publish_views": True}}
    env = {k: v for k, v in os.environ.items() if k != "_ROS_WHEELS_BOOTSTRAP_COMPLETE"}
    supervisor = subprocess.run(
        [
            sys.executable,
            "-m",
            "deploy.supervisor",
            "--config",
            str(REPO / "deploy/configs/oracle_reach.json"),
            "--run-dir",
            str(run_dir),
            "--set",
            "envs_per_sim_node=3",
            "stop_timeout_s=5",
            f"domain_id={os.environ['ROS_DOMAIN_ID']}",
            f"learner={json.dumps(learner)}",
            f"parameters={json.dumps(parameters)}",
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert supervisor.returncode == 0 and "exit learner returncode=0" in supervisor.stdout, (
        supervisor.stdout + supervisor.stderr
    )
    versions = [json.loads(line)["version"] for line in (run_dir / "metrics" / "metrics.jsonl").open()]
    assert versions == [1, 2]

    counts, weights = {}, []
    with AnyReader([run_dir / "bag"]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)  # raises on a message that does not decode
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == WEIGHTS:
                weights.append(msg)
    # Everything the graph publishes: the deploy default records every topic.
    for k in range(2):
        for name in ("env_step", "actions", "env0/joint_states", "env2/joint_states"):
            assert f"/sim{k}/{name}" in topics, sorted(topics)
    assert topics[WEIGHTS] == "precontrol_interfaces/msg/PolicyWeights"
    assert topics["/precontrol/rollouts"] == "precontrol_interfaces/msg/RolloutChunk"
    assert "/precontrol/metrics" in topics
    assert set(counts) == set(topics) and all(n > 0 for n in counts.values()), counts
    assert counts["/precontrol/rollouts"] >= 4  # one chunk per actor per version, two versions

    key = run_scoped_key(
        bytes.fromhex((run_dir / "weights.key").read_text().strip()), (run_dir / "run_id").read_text().strip()
    )
    recorded = [w.version for w in weights]
    # Not necessarily from version 0: the weights' latched history is one message, and in this tiny run the
    # learner's first update can come before discovery has matched the recorder to its new weights publisher
    # (seen under load: [1, 2] and [2]); the recorder then gets the newest version, as rosbag2 would.
    assert recorded and recorded == sorted(recorded) and recorded[-1] == versions[-1], recorded
    previous = None
    for msg in weights:
        verified = verify_weights(msg, key, newer_than=previous)
        assert verified.version == msg.version and verified.state_dict
        previous = msg.version
        with pytest.raises(WeightsRejected, match="bad signature"):
            verify_weights(msg, bytes(32))
