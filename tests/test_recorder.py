"""The recorder node in its own process over real DDS; its bag read back with rosbags (an independent reader)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from ros_helpers import stop_process, wait_for
from rosbags.highlevel import AnyReader

from bag.reader import BagReader
from bag.recover import recover

ROOT = Path(__file__).resolve().parents[1]
N = 60

# Publishes deterministic messages (value i in each) after every stream has a subscriber (or those named in a
# fourth argument, comma-separated), plus one latched 1 MiB PolicyWeights on /weights published before anyone
# listens.
PUBLISHER = r"""
import collections, sys, time, array
import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, DurabilityPolicy
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float64MultiArray, String
from precontrol_interfaces.msg import ActionBatch, PolicyWeights
count, rate, linger = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
rclpy.init()
node = Node("test_publisher")
weights = node.create_publisher(PolicyWeights, "/weights",
                                QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
weights.publish(PolicyWeights(version=1, format="safetensors", config="{}", payload=bytes(range(256)) * 4096,
                              signature=bytes(32)))
latched = QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL)
pubs = {"/latched": node.create_publisher(String, "/latched", latched),
        "/camera/image": node.create_publisher(Image, "/camera/image", 10),
        "/joint_states": node.create_publisher(JointState, "/joint_states", 10),
        "/commands": node.create_publisher(Float64MultiArray, "/commands", 10),
        "/actions": node.create_publisher(ActionBatch, "/actions", 10)}
# Subscribers wanted per topic before publishing: a topic named twice needs two.
awaited = collections.Counter(sys.argv[4].split(",") if len(sys.argv) > 4 else list(pubs))
deadline = time.time() + 20
while any(pubs[t].get_subscription_count() < n for t, n in awaited.items()) and time.time() < deadline:
    rclpy.spin_once(node, timeout_sec=0.05)
time.sleep(0.5)
print("publishing", flush=True)
for i in range(count):
    stamp = node.get_clock().now().to_msg()
    stamp.sec, stamp.nanosec = i, 1000 * i
    img = Image(height=6, width=8, encoding="rgb8", step=24)
    img.header.stamp = stamp
    img.data = bytes((i + k) % 256 for k in range(6 * 8 * 3))
    pubs["/camera/image"].publish(img)
    js = JointState(name=["j0", "j1"], position=[float(i), -float(i)], velocity=[0.5 * i, 0.0])
    js.header.stamp = stamp
    pubs["/joint_states"].publish(js)
    pubs["/commands"].publish(Float64MultiArray(data=[0.25 * i, 1.0]))
    ab = ActionBatch(sequence=i, policy_version=7, num_envs=1, action_dim=2, actions=array.array("f", [i, i + 0.5]))
    ab.header.stamp = stamp
    pubs["/actions"].publish(ab)
    if i < 5:
        pubs["/latched"].publish(String(data=f"latched-{i}"))
    rclpy.spin_once(node, timeout_sec=0)
    time.sleep(1.0 / rate)
time.sleep(linger)
print("done", flush=True)
"""

STREAMS = [
    "/latched:std_msgs/msg/String",
    "/camera/image:sensor_msgs/msg/Image",
    "/joint_states:sensor_msgs/msg/JointState",
    "/commands:std_msgs/msg/Float64MultiArray",
    "/actions:precontrol_interfaces/msg/ActionBatch",
]


def ros_env(tmp_path: Path) -> dict:
    env = dict(os.environ, ROS_LOG_DIR=str(tmp_path / "roslog"), PYTHONPATH=str(ROOT))
    return env


def start_recorder(bag_dir: Path, tmp_path: Path, topics=STREAMS, **params) -> subprocess.Popen:
    args = [
        sys.executable,
        "-m",
        "nodes.recorder_node",
        "--ros-args",
        "-p",
        f"output_dir:={bag_dir}",
        "-p",
        "topics:=[" + ",".join(f"'{t}'" for t in topics) + "]",
    ]
    for key, value in params.items():
        args += ["-p", f"{key}:={value}"]
    log = open(tmp_path / "recorder.log", "ab")
    proc = subprocess.Popen(args, cwd=ROOT, env=ros_env(tmp_path), stdout=log, stderr=subprocess.STDOUT)
    wait_for_text(tmp_path / "recorder.log", "recording to", proc)
    return proc


def wait_for_text(path: Path, text: str, proc: subprocess.Popen, timeout: float = 20.0):
    def logged() -> bool:
        return path.exists() and text in path.read_text(errors="replace")

    if not wait_for(lambda: logged() or proc.poll() is not None, timeout):
        raise TimeoutError(f"no {text!r} in {path}")
    if not logged():
        raise RuntimeError(f"process exited {proc.returncode}: {path.read_text(errors='replace')}")


def publish(tmp_path: Path, count=N, rate=100.0, linger=1.0, awaited: list[str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-c",
            PUBLISHER,
            str(count),
            str(rate),
            str(linger),
            *([",".join(awaited)] if awaited else []),
        ],
        cwd=ROOT,
        env=ros_env(tmp_path),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def rosbags_messages(path: Path) -> dict:
    """topic -> list of (deserialized message, log_time) read with rosbags."""
    out = {}
    with AnyReader([path]) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((reader.deserialize(raw, conn.msgtype), t))
    return out


def check_stream_values(msgs: dict, count: int):
    for i, (img, _) in enumerate(msgs["/camera/image"][:count]):
        assert (img.height, img.width, img.encoding, img.step) == (6, 8, "rgb8", 24)
        assert bytes(img.data) == bytes((i + k) % 256 for k in range(144))
        assert (img.header.stamp.sec, img.header.stamp.nanosec) == (i, 1000 * i)
    for i, (js, _) in enumerate(msgs["/joint_states"][:count]):
        assert list(js.name) == ["j0", "j1"]
        assert js.position.tolist() == [i, -i] and js.velocity.tolist() == [0.5 * i, 0.0]
        assert len(js.effort) == 0
    for i, (cmd, _) in enumerate(msgs["/commands"][:count]):
        assert cmd.data.tolist() == [0.25 * i, 1.0]
    for i, (ab, _) in enumerate(msgs["/actions"][:count]):
        assert (ab.sequence, ab.policy_version, ab.num_envs, ab.action_dim) == (i, 7, 1, 2)
        assert np.array_equal(ab.actions, np.array([i, i + 0.5], np.float32))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One recording of the test publisher, stopped with SIGINT."""
    tmp_path = tmp_path_factory.mktemp("rec")
    bag_dir = tmp_path / "bag"
    recorder = start_recorder(bag_dir, tmp_path)
    try:
        before = time.time_ns()
        pub = publish(tmp_path)
        out, _ = pub.communicate(timeout=60)
        assert pub.returncode == 0, out
        time.sleep(0.5)
    finally:  # a failed publisher must not leave the recorder running
        returncode = stop_process(recorder)[0]
    assert returncode == 128 + signal.SIGINT, (tmp_path / "recorder.log").read_text()
    return bag_dir, before, time.time_ns()


def test_every_message_recorded_equal_to_what_was_published(recorded):
    bag_dir, before, after = recorded
    msgs = rosbags_messages(bag_dir)
    for topic in ("/camera/image", "/joint_states", "/commands", "/actions"):
        assert len(msgs[topic]) == N, topic
    check_stream_values(msgs, N)
    # The latched weights were published before the recorder subscribed: kept through transient_local.
    assert [(m.version, m.format) for m, _ in msgs["/weights"]] == [(1, "safetensors")]
    assert bytes(msgs["/weights"][0][0].payload) == bytes(range(256)) * 4096
    assert [m.data for m, _ in msgs["/latched"]] == [f"latched-{i}" for i in range(5)]
    times = [t for _, t in msgs["/joint_states"]]
    assert times == sorted(times) and before < times[0] and times[-1] < after
    # Nothing was lost, and the recorder's sequence-gap count agrees (its closing line names each topic with
    # a non-zero count).
    closing = [line for line in (bag_dir.parent / "recorder.log").read_text().splitlines() if "closed " in line]
    assert "lost (sequence gaps)" in closing[0]
    assert not any(
        f", {topic}: " in closing[0]
        for topic in ("/camera/image", "/joint_states", "/commands", "/actions", "/latched", "/weights")
    )


def test_file_is_structured_like_rosbag2(recorded):
    bag_dir, _, _ = recorded
    files = sorted(bag_dir.glob("*.mcap"))
    assert [f.name for f in files] == ["bag_0.mcap"] and (bag_dir / "metadata.yaml").is_file()
    with open(files[0], "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        image_schema = schemas["sensor_msgs/msg/Image"]
        assert image_schema.encoding == "ros2msg"
        assert b"\n" + b"=" * 80 + b"\nMSG: std_msgs/Header\n" in image_schema.data
        assert b"MSG: builtin_interfaces/Time" in image_schema.data
        channels = {c.topic: c for c in summary.channels.values()}
        assert all(c.message_encoding == "cdr" for c in channels.values())
        assert "durability: transient_local" in channels["/weights"].metadata["offered_qos_profiles"]
        assert "durability: volatile" in channels["/joint_states"].metadata["offered_qos_profiles"]
        assert all(c.metadata["topic_type_hash"].startswith("RIHS01_") for c in channels.values())
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        assert summary.statistics.message_count == sum(summary.statistics.channel_message_counts.values())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert "message_count: " in metadata["rosbag2"]["serialized_metadata"]
        for _, _channel, message in reader.iter_messages(topics=["/commands"]):
            assert message.publish_time <= message.log_time < message.publish_time + 1_000_000_000


def test_resubscribing_to_a_latched_topic_records_its_history_once(tmp_path):
    bag_dir = tmp_path / "bag"
    # Slow polling: the up-front (volatile) subscription receives /latched live first; the poll then finds
    # the transient_local publisher and subscribes again, and the new subscription gets the history again.
    recorder = start_recorder(bag_dir, tmp_path, all_topics="false", poll_period_s=5.0)
    pub = publish(tmp_path, count=20, linger=6.0)
    out, _ = pub.communicate(timeout=60)
    assert pub.returncode == 0, out
    assert stop_process(recorder)[0] == 128 + signal.SIGINT
    qos = BagReader(bag_dir).topics["/latched"].offered_qos_profiles
    assert "durability: transient_local" in qos
    assert [m.data for m, _ in rosbags_messages(bag_dir)["/latched"]] == [f"latched-{i}" for i in range(5)]
    assert "re-subscribed /latched" in (tmp_path / "recorder.log").read_text()


def test_sigkill_leaves_readable_files_and_recover_makes_them_whole(tmp_path):
    bag_dir = tmp_path / "bag"
    # Small chunks and files, so that a short run closes several of each before the kill.
    recorder = start_recorder(bag_dir, tmp_path, chunk_size=4096, max_file_bytes=8000)
    pub = publish(tmp_path, count=200, rate=100.0)
    while pub.stdout.readline().strip() != "publishing":
        assert pub.poll() is None
    # Kill once the recorder is into its second file (a fixed delay was too short on a loaded machine).
    wait_for(lambda: len(list(bag_dir.glob("*.mcap"))) >= 2, 20.0)
    time.sleep(0.3)
    recorder.kill()
    recorder.wait(timeout=10)
    pub.communicate(timeout=60)
    partial = BagReader(bag_dir)
    assert len(partial.files) >= 2
    assert all(f.complete for f in partial.files[:-1]) and not partial.files[-1].complete
    kept = list(partial.messages())
    assert len(kept) > 50, "chunks closed before the kill must be on disk"
    assert len([m for m in kept if m.topic == "/joint_states"]) < 200
    # The cut-short last file on its own, and the whole directory.
    last = partial.files[-1].path
    in_last = len(list(BagReader(last).messages()))
    assert in_last > 0 and recover(last, tmp_path / "last.mcap") == in_last
    with open(tmp_path / "last.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == in_last
    whole = tmp_path / "recovered"
    result = subprocess.run(
        [sys.executable, "-m", "bag.cli", "recover", str(bag_dir), str(whole)],
        cwd=ROOT,
        env=ros_env(tmp_path),
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr
    msgs = rosbags_messages(whole)
    assert sum(len(v) for v in msgs.values()) == len(kept)
    count = len(msgs["/camera/image"])
    assert count > 0 and count == len({t for _, t in msgs["/camera/image"]})
    check_stream_values(msgs, count)


def test_split_by_size(tmp_path):
    bag_dir = tmp_path / "bag"
    recorder = start_recorder(bag_dir, tmp_path, chunk_size=2048, max_file_bytes=8192)
    pub = publish(tmp_path)
    out, _ = pub.communicate(timeout=60)
    assert pub.returncode == 0, out
    time.sleep(0.5)
    assert stop_process(recorder, signal.SIGTERM)[0] == 128 + signal.SIGTERM
    files = sorted(bag_dir.glob("*.mcap"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    assert len(files) >= 3
    assert [f.name for f in files] == [f"bag_{i}.mcap" for i in range(len(files))]
    msgs = rosbags_messages(bag_dir)
    assert all(len(msgs[t]) == N for t in ("/camera/image", "/joint_states", "/commands", "/actions"))
    check_stream_values(msgs, N)


def test_listed_topics_only_and_a_restart_records_beside_the_first_bag(tmp_path):
    bag_dir = tmp_path / "bag"
    # /commands without a type: subscribed once discovery finds its publisher.
    first = start_recorder(
        bag_dir, tmp_path, topics=["/joint_states:sensor_msgs/msg/JointState", "/commands"], all_topics="false"
    )
    second = start_recorder(bag_dir, tmp_path, topics=["/commands:std_msgs/msg/Float64MultiArray"], all_topics="false")
    pub = publish(tmp_path, count=20, awaited=["/joint_states", "/commands", "/commands"])
    out, _ = pub.communicate(timeout=60)
    assert pub.returncode == 0, out
    time.sleep(0.5)
    assert stop_process(first)[0] == 128 + signal.SIGINT and stop_process(second)[0] == 128 + signal.SIGINT
    assert set(rosbags_messages(bag_dir)) == {"/joint_states", "/commands"}
    assert len(rosbags_messages(bag_dir)["/joint_states"]) == 20
    # The second recorder found bag/ taken and wrote bag_1/ instead.
    second_bag = rosbags_messages(tmp_path / "bag_1")
    assert set(second_bag) == {"/commands"} and len(second_bag["/commands"]) == 20


def test_exclude_regex_wins_over_listed_and_discovered_topics(tmp_path):
    """rosbag2's --exclude-regex, matched anywhere in the name: it leaves out a topic listed with its type
    (/camera/image) and one found by graph polling (/weights), and nothing else."""
    bag_dir = tmp_path / "bag"
    recorder = start_recorder(bag_dir, tmp_path, exclude_regex="'^/camera/|eights$'")
    pub = publish(tmp_path, count=20, awaited=["/latched", "/joint_states", "/commands", "/actions"])
    out, _ = pub.communicate(timeout=60)
    assert pub.returncode == 0, out
    time.sleep(0.5)
    assert stop_process(recorder)[0] == 128 + signal.SIGINT
    recorded = rosbags_messages(bag_dir)
    assert {"/latched", "/joint_states", "/commands", "/actions"} <= set(recorded)
    assert not {"/camera/image", "/weights"} & set(recorded)
    assert len(recorded["/joint_states"]) == 20


def test_an_invalid_exclude_regex_stops_the_recorder_with_its_name(tmp_path):
    recorder = subprocess.Popen(
        [sys.executable, "-m", "nodes.recorder_node", "--ros-args", "-p", f"output_dir:={tmp_path / 'bag'}",
         "-p", "exclude_regex:='/camera/(image'"],
        cwd=ROOT, env=ros_env(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    out, _ = recorder.communicate(timeout=60)
    assert recorder.returncode != 0
    assert "exclude_regex '/camera/(image' is not a regular expression" in out
