"""ROS transport figures with precontrol's conversions, between two processes on one machine:
- sensor_msgs/Image rgb8 round trip (numpy_to_image -> DDS -> image_to_numpy -> small reply), 64/128/224 px;
- 1 MB policy weights broadcast: pack_weights (safetensors + HMAC) -> WEIGHTS_QOS topic -> verify_weights;
- conversion cost of graph-sized messages: an ImageBatch of 8 x 224x224, a RolloutChunk of 32 steps x 8
  envs of embedding (384) + proprio (9), the default encoder's outputs for 16 envs (EmbeddingBatch 16 x 192;
  TokenBatch 16 x 64 x 192 in half precision) and a RolloutChunk of 32 steps x 16 envs of those tokens + proprio
  (18), each to the message and back (including CDR serialisation).
Prints one JSON line.  Usage: deploy/env.sh sourced, then `python bench/ros_transport.py [--count N]`.
"""

import argparse
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 101)))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
import torch  # noqa: E402
from precontrol_interfaces.msg import PolicyWeights  # noqa: E402
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from msgs_py.image import numpy_to_image  # noqa: E402
from msgs_py.image_codec import image_to_numpy  # noqa: E402
from msgs_py.rollout import read_rollout, rollout_msg  # noqa: E402
from msgs_py.steps import (  # noqa: E402
    embedding_batch_msg,
    image_batch_msg,
    read_embedding_batch,
    read_image_batch,
    read_token_batch,
    token_batch_msg,
)
from msgs_py.weights import pack_weights, verify_weights  # noqa: E402
from msgs_py.weights_key import KEY_ENV, load_weights_key, new_weights_key  # noqa: E402
from nodes.base import run_node  # noqa: E402
from nodes.graph import STEP_QOS, WEIGHTS_QOS  # noqa: E402
from tests.rollouts import random_rollout  # noqa: E402

SIZES = (64, 128, 224)


class EchoNode(Node):
    """The far side: answers each image and each verified weights message on /bench/ack."""

    def __init__(self):
        super().__init__("bench_echo")
        self.key = load_weights_key()
        self.ack = self.create_publisher(Float64MultiArray, "/bench/ack", STEP_QOS)
        self.create_subscription(Image, "/bench/image", self.on_image, STEP_QOS)
        self.create_subscription(PolicyWeights, "/bench/weights", self.on_weights, WEIGHTS_QOS)

    def on_image(self, msg: Image) -> None:
        pixels = image_to_numpy(msg)
        self.ack.publish(Float64MultiArray(data=[float(msg.header.stamp.nanosec), float(pixels[0, 0, 0])]))

    def on_weights(self, msg: PolicyWeights) -> None:
        received = time.monotonic()
        verified = verify_weights(msg, self.key)
        self.ack.publish(Float64MultiArray(data=[float(verified.version), received, time.monotonic()]))


def percentiles_us(seconds: list[float]) -> dict[str, float]:
    return {
        "median_us": round(float(np.median(seconds)) * 1e6, 1),
        "p99_us": round(float(np.percentile(seconds, 99)) * 1e6, 1),
    }


def time_conversions(repeats: int = 20) -> dict:
    """Median ms to build the message, serialise, deserialise and read it back, per graph-sized message."""
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (8, 224, 224, 3), dtype=np.uint8)
    rollout = random_rollout(rng, 32, 8, {"embedding": 384, "proprio": 9}, 7, episodes=4)
    embeddings = rng.standard_normal((16, 192)).astype(np.float32)
    tokens = rng.standard_normal((16, 64, 192)).astype(np.float32)
    token_shapes = {"tokens": (64, 192), "proprio": (18,)}
    token_rollout = random_rollout(rng, 32, 16, token_shapes, 9, episodes=4)
    cases = {
        "image_batch_8x224": (lambda: image_batch_msg(0, images), read_image_batch),
        "rollout_32x8x393": (lambda: rollout_msg(rollout), read_rollout),
        "embedding_batch_16x192": (lambda: embedding_batch_msg(0, embeddings, "default"), read_embedding_batch),
        "token_batch_16x64x192_fp16": (lambda: token_batch_msg(0, tokens, "default"), read_token_batch),
        "rollout_32x16_tokens_64x192": (
            lambda: rollout_msg(token_rollout),
            lambda msg: read_rollout(msg, obs_shapes=token_shapes),
        ),
    }
    results = {}
    for name, (build, read) in cases.items():
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            msg = build()
            read(deserialize_message(serialize_message(msg), type(msg)))
            times.append(time.perf_counter() - start)
        results[name] = {"bytes": len(serialize_message(msg)), "ms": round(float(np.median(times)) * 1e3, 2)}
    return results


def measure(count: int) -> dict:
    key = new_weights_key()
    far_side = subprocess.Popen([sys.executable, __file__, "--echo"], env=dict(os.environ, **{KEY_ENV: key.hex()}))
    rclpy.init()
    node = rclpy.create_node("bench_driver")
    acks = []
    node.create_subscription(Float64MultiArray, "/bench/ack", lambda msg: acks.append(list(msg.data)), STEP_QOS)
    images = node.create_publisher(Image, "/bench/image", STEP_QOS)
    weights = node.create_publisher(PolicyWeights, "/bench/weights", WEIGHTS_QOS)
    executor = EventsExecutor()
    executor.add_node(node)

    def wait_ack(expected: int, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while len(acks) < expected:
            if time.monotonic() > deadline:
                raise RuntimeError(f"no reply from the echo process after {timeout} s")
            executor.spin_once(timeout_sec=0.01)

    try:
        deadline = time.monotonic() + 30
        while (
            images.get_subscription_count() == 0
            or weights.get_subscription_count() == 0
            or node.count_publishers("/bench/ack") == 0
        ):
            if time.monotonic() > deadline:
                raise RuntimeError("echo process not discovered within 30 s")
            executor.spin_once(timeout_sec=0.05)
        time.sleep(0.5)  # let the ack subscription match in both directions
        results = {"executor": "EventsExecutor", "count": count}
        for size in SIZES:
            pixels = np.random.default_rng(0).integers(0, 256, (size, size, 3), dtype=np.uint8)
            times, convert = [], []
            for i in range(count + 10):
                start = time.perf_counter()
                msg = numpy_to_image(pixels)
                convert.append(time.perf_counter() - start)
                msg.header.stamp.nanosec = i
                images.publish(msg)
                wait_ack(len(acks) + 1)
                times.append(time.perf_counter() - start)
            results[f"image_{size}_round_trip"] = percentiles_us(times[10:])
            results[f"image_{size}_to_msg"] = percentiles_us(convert[10:])
        state = {"layer.weight": torch.randn(512, 512), "layer.bias": torch.randn(512)}  # 1 MiB of float32
        pack, delivered, verified = [], [], []
        for version in range(1, count // 10 + 6):
            start = time.monotonic()
            msg = pack_weights(state, version, key, {"obs_kind": "pixels"})
            packed = time.monotonic()
            weights.publish(msg)
            wait_ack(len(acks) + 1)
            _, received, done = acks[-1]
            pack.append(packed - start)
            delivered.append(received - packed)
            verified.append(done - received)
        results["weights_1mb"] = {
            "payload_bytes": len(msg.payload),
            "pack_ms": round(float(np.median(pack[5:])) * 1e3, 2),
            "publish_to_receive_ms": round(float(np.median(delivered[5:])) * 1e3, 2),
            "verify_ms": round(float(np.median(verified[5:])) * 1e3, 2),
        }
        return results
    finally:
        far_side.send_signal(2)
        if far_side.wait(timeout=10) != 0:
            print(f"echo process exited {far_side.returncode}", file=sys.stderr)
        node.destroy_node()
        rclpy.try_shutdown()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=200, help="measured messages per image size")
    parser.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo:
        sys.exit(run_node(EchoNode, args=[]))
    else:
        print(json.dumps({**measure(args.count), "conversions": time_conversions()}))


if __name__ == "__main__":
    main()
