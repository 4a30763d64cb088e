"""In-test ROS helpers: an rclpy context with a node that collects what arrives on topics."""
import json
import time

import rclpy
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import String

from nodes.graph import STEP_QOS


class Listener:
    """Collects the JSON String messages of talker nodes; use as a context manager."""

    def __init__(self, name: str = "test_listener"):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.messages: dict[str, list[dict]] = {}

    def listen(self, topic: str) -> None:
        self.messages[topic] = []
        self.node.create_subscription(String, topic, lambda msg: self.messages[topic].append(json.loads(msg.data)),
                                      STEP_QOS)

    def spin_until(self, condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.05)
        return condition()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
