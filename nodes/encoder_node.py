"""The encoder node: the frozen ViT for the images of all sim nodes, batched across them.

    python -m nodes.encoder_node --ros-args -r __node:=encoder -p encoder:=default \
        -p "sim_namespaces:=['/sim0', '/sim1']"

It subscribes to `<ns>/images` (ImageBatch) of every sim namespace and answers each with `<ns>/embeddings`
(EmbeddingBatch: same header and sequence, the encoder's name), or with output:=tokens `<ns>/tokens` (TokenBatch:
the patch tokens in half precision, for policies that pool them themselves; the CLS token is not sent). Dynamic
batching: pending image batches are encoded together as soon as every sim node has one waiting (in lock step none
can send more before it is answered) or max_batch images are waiting, and at the latest max_wait_s after the oldest
arrived. Each batch received is answered (`embedding_batches`), replaced by a newer one of its sim node
(`stale_batches`), or malformed (an empty batch, mixed or zero sizes, a bad encoding, step or data size).
"""

import functools
import sys
import time

import numpy as np
import torch
from precontrol_interfaces.msg import EmbeddingBatch, ImageBatch, TokenBatch

from learner.rl.config import ENCODER_OUTPUTS
from learner.vision.encoder import load_encoder
from msgs_py.steps import embedding_batch_msg, read_image_batch, token_batch_msg
from msgs_py.topics import EMBEDDINGS, IMAGES, TOKENS
from nodes.base import PrecontrolNode, run_node
from nodes.diagnostics import Diagnostics
from nodes.graph import STEP_QOS
from nodes.parameters import EncoderNodeConfig


def topic(namespace: str, name: str) -> str:
    return f"{namespace.rstrip('/')}/{name}" if namespace else name


def read_images(msg: ImageBatch) -> tuple[ImageBatch, np.ndarray]:
    """-> (the message, its images (N, H, W, 3) uint8 RGB); ValueError for an empty batch, mixed sizes, or an
    image whose encoding, step or data size is wrong."""
    return msg, read_image_batch(msg)


class EncoderNode(PrecontrolNode[EncoderNodeConfig]):
    def __init__(self):
        super().__init__("encoder", EncoderNodeConfig)
        c = self.config
        if c.output not in ENCODER_OUTPUTS:
            raise ValueError(f"output must be one of {ENCODER_OUTPUTS}, got {c.output!r}")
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
            if c.output == "tokens":
                self.publishers_[ns] = self.create_publisher(TokenBatch, topic(ns, TOKENS), STEP_QOS)
            else:
                self.publishers_[ns] = self.create_publisher(EmbeddingBatch, topic(ns, EMBEDDINGS), STEP_QOS)
            self.subscribe(
                ImageBatch, topic(ns, IMAGES), functools.partial(self.on_images, ns), STEP_QOS, parse=read_images
            )
        self.busy_s = 0.0
        self.images_done = 0
        self.window_started = time.monotonic()
        self.create_timer(c.max_wait_s / 2, self.check_wait)
        self.create_timer(c.diagnostics_period_s, self.publish_diagnostics)
        self.get_logger().info(
            f"encoder {c.encoder!r} ({self.encoder.config}, {self.encoder.dtype}, {c.output}) serving "
            f"{[topic(ns, IMAGES) for ns in namespaces]}"
        )

    def on_images(self, namespace: str, received: tuple[ImageBatch, np.ndarray]) -> None:
        msg, images = received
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
            embeddings = self.encode(np.concatenate([pending[ns][1] for ns in group]))
            offset = 0
            for ns in group:
                msg, images, arrived = pending[ns]
                out = self.message(msg, embeddings[offset : offset + len(images)])
                offset += len(images)
                self.publishers_[ns].publish(out)
                self.diagnostics.count("embedding_batches")
                self.diagnostics.sample("image_to_embedding_s", time.monotonic() - arrived)
            self.diagnostics.sample("batch_images", len(embeddings))
            self.images_done += len(embeddings)
            self.diagnostics.count("images_encoded", len(embeddings))
            self.diagnostics.count("batches")
        self.busy_s += time.monotonic() - started

    def encode(self, images: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) uint8 -> (N, D) embeddings, or with output "tokens" the patch tokens (N, L, D)."""
        if self.config.output == "tokens":
            return self.encoder.encode_tokens(images)[:, 1:]
        return self.encoder.encode(images)

    def message(self, images: ImageBatch, encoded: np.ndarray) -> EmbeddingBatch | TokenBatch:
        """The answer to `images`: what encode() made of them, with their header and sequence."""
        if self.config.output == "tokens":
            return token_batch_msg(images.sequence, encoded, self.config.encoder, images.header)
        return embedding_batch_msg(images.sequence, encoded, self.config.encoder, images.header)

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
