"""A tiny real node for the node-toolkit and supervisor tests, built on nodes/base.py.

Publishes JSON {"count", "label", "period", "received", "malformed", "pid"} on `count` every `period`
seconds, and reads sensor_msgs/Image on `images` (a malformed one is counted by the guard, not fatal);
its destroy_node takes `clean_up_s`.
    python tests/talker_node.py --ros-args -p label:=x -r __ns:=/t
"""
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

from sensor_msgs.msg import Image  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from msgs_py.image import image_to_numpy  # noqa: E402
from nodes.base import PrecontrolNode, run_node  # noqa: E402
from nodes.graph import STEP_QOS  # noqa: E402


@dataclass
class TalkerConfig:
    period: float = 0.05
    """seconds between counts"""
    label: str = "talker"
    """echoed in every message, to check parameter overrides"""
    clean_up_s: float = 0.0
    """how long destroy_node takes: a stand-in for a clean-up that hangs"""


class TalkerNode(PrecontrolNode):
    def __init__(self):
        super().__init__("talker", TalkerConfig)
        self.count = 0
        self.received = 0
        self.publisher = self.create_publisher(String, "count", STEP_QOS)
        self.subscribe(Image, "images", self.on_image, STEP_QOS)
        self.create_timer(self.config.period, self.publish_count)

    def on_image(self, msg: Image) -> None:
        image_to_numpy(msg)
        self.received += 1

    def publish_count(self) -> None:
        self.count += 1
        self.publisher.publish(String(data=json.dumps({
            "count": self.count, "label": self.config.label, "period": self.config.period,
            "received": self.received, "malformed": sum(self.malformed_messages.values()), "pid": os.getpid()})))


    def destroy_node(self):
        time.sleep(self.config.clean_up_s)
        super().destroy_node()


if __name__ == "__main__":
    sys.exit(run_node(TalkerNode))
