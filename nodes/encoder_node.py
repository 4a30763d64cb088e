"""The encoder node: the frozen ViT for the images of all sim nodes, batched across them.

    python -m nodes.encoder_node --ros-args -r __node:=encoder -p encoder:=default \
        -p "sim_namespaces:=['/sim0', '/sim1']"

It subscribes to `<ns>/images` (ImageBatch) of every sim namespace and answers each with `<ns>/embeddings`
(EmbeddingBatch: same header and sequence, the encoder's name). Dynamic batching: pending image batches are
encoded together as soon as every sim node has one waiting (in lock step none can send more before it is
answered) or max_batch images are waiting, and at the latest max_wait_s after the oldest arrived.
"""
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from learner.encoder import load_encoder
from msgs_py.steps import embedding_batch_msg, read_image_batch
from nodes.base import PrecontrolNode, run_node
from nodes.diagnostics import Diagnostics
from nodes.graph import EMBEDDINGS, IMAGES, STEP_QOS
from precontrol_interfaces.msg import EmbeddingBatch, ImageBatch


@dataclass
class EncoderNodeConfig:
    encoder: str = "default"
    """"default" (the shipped MAE encoder), "random", or a checkpoint path (learner.encoder.load_encoder)"""
    sim_namespaces: list[str] = field(default_factory=list)
    """sim namespaces to serve; [] = this node's own namespace (relative topics)"""
    max_batch: int = 64
    """images that make a full batch"""
    max_wait_s: float = 0.005
    """longest wait for a fuller batch after the oldest pending image batch arrived"""
    precision: str = "auto"
    """"auto" (bf16 where the CPU computes it natively), "fp32" or "bf16" """
    runtime: str = "torch"
    """one of learner.encoder.RUNTIMES: "torch", or "torch-compile" (inductor: ~1.1-1.6x faster batches of
    ViT-S/16@224 here, no gain for the CPU default; compiles one graph per power-of-two batch size at start-up,
    10-20 s each); the onnxruntime ones suit single frames, not batches"""
    torch_threads: int = 1
    """torch threads of the forward pass"""
    diagnostics_period_s: float = 5.0
    """how often counters and throughput are published and written"""


def topic(namespace: str, name: str) -> str:
    return f"{namespace.rstrip('/')}/{name}" if namespace else name


class EncoderNode(PrecontrolNode):
    def __init__(self):
        super().__init__("encoder", EncoderNodeConfig)
        c = self.config
        torch.set_num_threads(c.torch_threads)
        self.encoder = load_encoder(c.encoder, precision=c.precision, runtime=c.runtime)
        started = time.monotonic()
        self.encoder.warm_up()
        self.get_logger().info(f"encoder runtime {c.runtime!r} ready in {time.monotonic() - started:.1f} s")
        self.diagnostics = Diagnostics(self, self.get_fully_qualified_name().strip("/").replace("/", "_"))
        namespaces = list(c.sim_namespaces) or [""]
        self.pending: dict[str, tuple[ImageBatch, np.ndarray, float]] = {}  # namespace -> newest waiting batch
        self.publishers_ = {}
        for ns in namespaces:
            self.publishers_[ns] = self.create_publisher(EmbeddingBatch, topic(ns, EMBEDDINGS), STEP_QOS)
            self.subscribe(ImageBatch, topic(ns, IMAGES), lambda msg, ns=ns: self.on_images(ns, msg), STEP_QOS)
        self.busy_s = 0.0
        self.images_done = 0
        self.window_started = time.monotonic()
        self.create_timer(c.max_wait_s / 2, self.check_wait)
        self.create_timer(c.diagnostics_period_s, self.publish_diagnostics)
        self.get_logger().info(f"encoder {c.encoder!r} ({self.encoder.config}, {self.encoder.dtype}) serving "
                               f"{[topic(ns, IMAGES) for ns in namespaces]}")

    def on_images(self, namespace: str, msg: ImageBatch) -> None:
        images = read_image_batch(msg)
        if namespace in self.pending:
            # Lock step: a newer batch from the same sim means it re-sent or moved on; the old one is stale.
            self.diagnostics.count("stale_batches")
        self.pending[namespace] = (msg, images, time.monotonic())
        waiting = sum(len(images) for _, images, _ in self.pending.values())
        if len(self.pending) == len(self.publishers_) or waiting >= self.config.max_batch:
            self.encode_pending()

    def check_wait(self) -> None:
        if self.pending and time.monotonic() - min(t for _, _, t in self.pending.values()) >= self.config.max_wait_s:
            self.encode_pending()

    def encode_pending(self) -> None:
        pending, self.pending = self.pending, {}
        started = time.monotonic()
        by_shape: dict[tuple, list[str]] = {}
        for ns, (_, images, _) in pending.items():
            by_shape.setdefault(images.shape[1:], []).append(ns)
        for group in by_shape.values():
            embeddings = self.encoder.encode(np.concatenate([pending[ns][1] for ns in group]))
            offset = 0
            for ns in group:
                msg, images, arrived = pending[ns]
                out = embedding_batch_msg(msg.sequence, embeddings[offset:offset + len(images)],
                                          self.config.encoder, msg.header)
                offset += len(images)
                self.publishers_[ns].publish(out)
                self.diagnostics.sample("image_to_embedding_s", time.monotonic() - arrived)
            self.diagnostics.sample("batch_images", len(embeddings))
            self.images_done += len(embeddings)
            self.diagnostics.count("images_encoded", len(embeddings))
            self.diagnostics.count("batches")
        self.busy_s += time.monotonic() - started

    def publish_diagnostics(self) -> None:
        elapsed = time.monotonic() - self.window_started
        self.diagnostics.set("images_per_s", self.images_done / elapsed)
        # Throughput while busy: what the node sustains when it never waits for images.
        self.diagnostics.set("images_per_busy_s", self.images_done / self.busy_s if self.busy_s else 0.0)
        self.diagnostics.set("busy_fraction", self.busy_s / elapsed)
        self.images_done, self.busy_s, self.window_started = 0, 0.0, time.monotonic()
        self.diagnostics.publish()

    def destroy_node(self):
        self.diagnostics.write()
        super().destroy_node()


def main() -> int:
    return run_node(EncoderNode)


if __name__ == "__main__":
    sys.exit(main())
