"""nodes/base.py in real processes over real DDS: parameters and remapping, the malformed-message guard,
clean exit on SIGINT and SIGTERM, the deadline on a clean-up that hangs."""

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from ros_helpers import Listener, start_piped, stop_process
from sensor_msgs.msg import Image

from msgs_py.image import numpy_to_image
from nodes.base import CLEAN_UP_DEADLINE_S, PrecontrolNode, declare_config, run_node
from nodes.graph import STEP_QOS

TALKER = Path(__file__).with_name("talker_node.py")


def start_talker(*ros_args: str, tmp_path: Path) -> subprocess.Popen:
    return start_piped(
        [sys.executable, str(TALKER), "--ros-args", *ros_args], dict(os.environ, ROS_LOG_DIR=str(tmp_path / "ros_log"))
    )


def stop(process: subprocess.Popen, sig: signal.Signals, timeout: float = 5.0) -> tuple[int, float, str]:
    """stop_process, timed: -> (exit code, seconds from the signal to the exit, output)."""
    start = time.monotonic()
    returncode, output = stop_process(process, sig, timeout)
    return returncode, time.monotonic() - start, output


@pytest.fixture
def listener():
    with Listener() as listener:
        yield listener


def test_parameters_remapping_guard_and_sigint(listener, tmp_path):
    talker = start_talker(
        "-p", "label:=hello", "-p", "period:=0.1", "-r", "count:=renamed", "-r", "__ns:=/t1", tmp_path=tmp_path
    )
    try:
        listener.listen("/t1/renamed")
        messages = listener.messages["/t1/renamed"]
        assert listener.spin_until(lambda: len(messages) >= 2, timeout=20), "no counts from the talker"
        assert messages[-1]["label"] == "hello" and messages[-1]["period"] == 0.1
        assert messages[-1]["frozen"] > 10_000, "run_node left start-up's objects to the garbage collector"
        assert messages[-1]["count"] > messages[0]["count"]

        images = listener.node.create_publisher(Image, "/t1/images", STEP_QOS)
        assert listener.spin_until(lambda: images.get_subscription_count() == 1, timeout=10)
        malformed = numpy_to_image(np.zeros((4, 4, 3), np.uint8))
        malformed.data = bytes(5)
        images.publish(malformed)
        images.publish(numpy_to_image(np.zeros((4, 4, 3), np.uint8)))
        assert listener.spin_until(lambda: messages[-1]["received"] == 1, timeout=10), messages[-1]
        assert messages[-1]["malformed"] == 1
        count_after_malformed = messages[-1]["count"]
        assert listener.spin_until(lambda: messages[-1]["count"] > count_after_malformed + 2, timeout=10), (
            "the talker stopped after a malformed message"
        )
    finally:
        returncode, seconds, output = stop(talker, signal.SIGINT)
    assert returncode == 128 + signal.SIGINT, output  # stopped, not finished: a supervisor restarts it
    assert "dropped malformed message on /t1/images (1 so far): ValueError" in output
    assert "Traceback" not in output
    assert seconds < 3


def test_sigterm_stops_cleanly(listener, tmp_path):
    talker = start_talker("-r", "__ns:=/t2", tmp_path=tmp_path)
    listener.listen("/t2/count")
    assert listener.spin_until(lambda: listener.messages["/t2/count"], timeout=20)
    returncode, seconds, output = stop(talker, signal.SIGTERM)
    assert returncode == 128 + signal.SIGTERM, output
    assert "Traceback" not in output
    assert seconds < 3


def test_sigint_stops_a_node_started_with_sigint_ignored_as_stopped(listener, tmp_path):
    """`node &` in a script without job control starts the node with SIGINT ignored, which CPython then leaves
    alone; rclpy's handler still stops the node on SIGINT, and it must say it was stopped (130), not finished (0),
    or a supervisor takes it as done."""
    ros_args = ["--ros-args", "-r", "__ns:=/t4"]
    talker = start_piped(
        ["sh", "-c", 'trap "" INT; exec "$0" "$@"', sys.executable, str(TALKER), *ros_args],
        dict(os.environ, ROS_LOG_DIR=str(tmp_path / "ros_log")),
    )
    listener.listen("/t4/count")
    assert listener.spin_until(lambda: listener.messages["/t4/count"], timeout=20)
    returncode, seconds, output = stop(talker, signal.SIGINT)
    assert returncode == 128 + signal.SIGINT, output
    assert seconds < 3


@pytest.mark.parametrize(
    "hang_in, sig, stack", [("clean_up", signal.SIGINT, "in destroy_node"), ("callback", signal.SIGTERM, "in on_image")]
)
def test_a_node_that_hangs_in_c_ends_at_the_deadline(listener, tmp_path, hang_in, sig, stack):
    talker = start_talker(
        "-p", f"hang_in:={hang_in}", "-p", "period:=0.05", "-r", f"__ns:=/t3{hang_in}", tmp_path=tmp_path
    )
    listener.listen(f"/t3{hang_in}/count")
    counts = listener.messages[f"/t3{hang_in}/count"]
    assert listener.spin_until(lambda: counts, timeout=20)
    if hang_in == "callback":
        images = listener.node.create_publisher(Image, f"/t3{hang_in}/images", STEP_QOS)
        assert listener.spin_until(lambda: images.get_subscription_count() == 1, timeout=10)
        images.publish(numpy_to_image(np.zeros((4, 4, 3), np.uint8)))
        heard = len(counts)
        assert not listener.spin_until(lambda: len(counts) > heard + 1, timeout=1.0), "the callback did not hang"
    returncode, seconds, output = stop(talker, sig, timeout=CLEAN_UP_DEADLINE_S + 5)
    assert returncode == 128 + sig, output
    assert CLEAN_UP_DEADLINE_S <= seconds < CLEAN_UP_DEADLINE_S + 2, output
    assert "the node did not end within 4 s of its stop" in output
    assert stack in output, "no stack of the hung call"


def test_wrong_parameter_type_fails_with_its_name(tmp_path):
    talker = start_talker("-p", "period:=fast", tmp_path=tmp_path)
    output, _ = talker.communicate(timeout=30)
    assert talker.returncode != 0
    assert "parameter 'period' must be float, got 'fast'" in output


@dataclass
class ExampleConfig:
    rate: float = 2.5
    count: int = 3
    enabled: bool = False
    name: str = "x"
    gains: tuple[float, ...] = (1.0, 2.0)
    topics: list[str] = field(default_factory=lambda: ["a"])


def test_declare_config_defaults_and_overrides():
    context = rclpy.Context()
    rclpy.init(
        context=context,
        args=["--ros-args", "-p", "rate:=10", "-p", "enabled:=true", "-p", "gains:=[3, 4]", "-p", "topics:=[b, c]"],
    )
    try:
        node = rclpy.create_node("config_test", context=context)
        config = declare_config(node, ExampleConfig)
        assert config == ExampleConfig(rate=10.0, count=3, enabled=True, name="x", gains=(3.0, 4.0), topics=["b", "c"])
        assert isinstance(config.rate, float)
        assert node.get_parameter("count").value == 3
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


class FinishingNode(PrecontrolNode):
    """Ends its own process after three timer ticks, as the learner does when training is done."""

    def __init__(self):
        super().__init__("finishing", ExampleConfig)
        self.ticks = 0
        self.create_timer(0.01, self.tick)

    def tick(self):
        self.ticks += 1
        if self.ticks == 3:
            rclpy.try_shutdown()


@pytest.mark.parametrize("executor_type", [EventsExecutor, SingleThreadedExecutor])
def test_run_node_returns_when_the_node_shuts_down(executor_type):
    nodes = []
    assert run_node(lambda: nodes.append(FinishingNode()) or nodes[0], args=[], executor_type=executor_type) == 0
    assert nodes[0].ticks == 3
    assert not rclpy.ok()
