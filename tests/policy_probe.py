"""In-test side of the policy node's tests and benchmark: start the node processes, watch what they publish.

`Probe` is an rclpy node in the test process that records the commands arriving at the controller's topic
(with receive times), the newest joint states by name, the policy node's JSON status, and can publish the
e-stop and call services.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool, Float64MultiArray, String

REPO = Path(__file__).resolve().parents[1]
STANDIN = Path(__file__).with_name("standin_robot.py")


def start(argv: list[str], log_path: Path) -> subprocess.Popen:
    """A node process (inherits ROS_DOMAIN_ID / discovery range from the test session), output to log_path."""
    env = dict(os.environ, ROS_LOG_DIR=str(log_path.parent / "ros_log"), PYTHONUNBUFFERED="1")
    log = open(log_path, "w")
    return subprocess.Popen(argv, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)


def start_policy_node(bundle: Path, log_path: Path, *params: str, remaps: tuple[str, ...] = ()) -> subprocess.Popen:
    args = [f"bundle:={bundle}", *params]
    return start([sys.executable, "-m", "nodes.policy_node", "--ros-args",
                  *[a for p in args for a in ("-p", p)], *[a for r in remaps for a in ("-r", r)]], log_path)


def start_standin(log_path: Path, *params: str) -> subprocess.Popen:
    return start([sys.executable, str(STANDIN), "--ros-args", *[a for p in params for a in ("-p", p)]], log_path)


def stop(process: subprocess.Popen, timeout: float = 10.0) -> int:
    """SIGINT, then SIGKILL if it does not exit; returns the exit code."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    return process.returncode


class Probe:
    def __init__(self, command_topic: str = "/forward_position_controller/commands",
                 status_topic: str = "/policy/status", command_type=Float64MultiArray):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node("policy_probe", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.commands: list[tuple[float, np.ndarray]] = []
        self.command_numbers: list[int] = []  # the node's numbers for them, with trace:=true (Float64MultiArray)
        self.joints: dict[str, float] = {}
        self.status: dict = {}
        self.statuses: list[dict] = []
        self.node.create_subscription(command_type, command_topic, self._on_command, QoSProfile(depth=100))
        self.node.create_subscription(JointState, "/joint_states", self._on_joints, qos_profile_sensor_data)
        self.node.create_subscription(String, status_topic, self._on_status, QoSProfile(depth=100))
        self.estop = self.node.create_publisher(Bool, "/estop", QoSProfile(depth=10))

    def record(self, msg_type, topic: str, qos=None) -> list:
        """Every message that arrives on `topic` from now on, as (monotonic receive time, message)."""
        received: list = []
        self.node.create_subscription(msg_type, topic, lambda msg: received.append((time.monotonic(), msg)),
                                      qos or QoSProfile(depth=100))
        return received

    def spin_publishing(self, seconds: float, period: float, publish) -> None:
        """Spin for `seconds`, calling publish() every `period` seconds."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            publish()
            self.spin_for(period)

    def _on_command(self, msg) -> None:
        data = msg.points[0].positions if hasattr(msg, "points") else msg.data
        self.commands.append((time.monotonic(), np.array(data, np.float64)))
        self.command_numbers.append(msg.layout.data_offset if hasattr(msg, "layout") else None)

    def _on_joints(self, msg: JointState) -> None:
        self.joints = dict(zip(msg.name, msg.position))

    def _on_status(self, msg: String) -> None:
        self.status = json.loads(msg.data)
        self.statuses.append(self.status)

    def spin_until(self, condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return condition()

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def call(self, service_type, name: str, request, timeout: float = 10.0):
        client = self.node.create_client(service_type, name)
        assert self.spin_until(client.service_is_ready, timeout), f"service {name} not available"
        future = client.call_async(request)
        assert self.spin_until(future.done, timeout), f"service {name} did not answer"
        self.node.destroy_client(client)
        return future.result()

    def commands_since(self, t: float) -> list[np.ndarray]:
        return [c for when, c in self.commands if when >= t]

    def measured(self, names) -> np.ndarray:
        return np.array([self.joints[n] for n in names])

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
