"""Fuzz: over a thousand malformed messages on every topic that a node of the training graph subscribes, sent to ONE
running process of that node over real DDS: the sim node (ActionBatch), the encoder node (ImageBatch), the actor
node (EnvStep, EmbeddingBatch, PolicyWeights; and EnvStep, TokenBatch for an actor whose policy pools the tokens)
and the learner node (RolloutChunk).

A seeded generator makes the cases, sent as serialised bytes: wrong sizes and dims, truncated and oversized arrays,
NaN/Inf, empty batches, wrong and zero-size images, wrong encodings and steps, mixed image sizes, stale, duplicated,
out-of-order and future sequence numbers and stamps, unknown and old policy versions, bad signatures, signed weights
that do not make the policy or hold non-finite values, wrong encoder names, zero-length fields and mutated bytes.
Good messages go in between where a case needs them (a duplicate needs its original). Each burst fits the
subscriptions' queues, and the test waits until the node's diagnostics (/precontrol/metrics) account for every
message of it before the next: each message the node receives lands in exactly one of the figures of its topic
(`Topic.accounts`). Result: no crash, no hang, every message counted, and afterwards the node answers good input.
"""

import dataclasses
import json
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_probe import start, stop
from precontrol_interfaces.msg import (
    ActionBatch,
    EmbeddingBatch,
    EnvStep,
    ImageBatch,
    PolicyWeights,
    RolloutChunk,
    TokenBatch,
    TrainingMetrics,
)
from rclpy._rclpy_pybind11 import RCLError
from rclpy.publisher import Publisher
from rclpy.serialization import serialize_message
from ros_helpers import InProcessNode
from sensor_msgs.msg import Image
from test_policy_node_fuzz import mutate

from learner.rl.actor_critic import ActorCritic, ActorCriticSpec
from learner.rl.chunk import Rollout
from learner.rl.config import TOKEN_POOLINGS
from msgs_py.fields import MAX_MAGNITUDE
from msgs_py.metrics import read_metrics
from msgs_py.rollout import rollout_msg
from msgs_py.steps import (
    EnvStepArrays,
    action_batch_msg,
    embedding_batch_msg,
    env_step_msg,
    read_token_batch,
    token_batch_msg,
)
from msgs_py.topics import METRICS, POLICY_WEIGHTS, ROLLOUTS
from msgs_py.weights import _signature, pack_weights
from nodes.graph import METRICS_QOS, ROLLOUT_QOS, STEP_QOS, WEIGHTS_QOS
from sim import EnvConfig
from sim.env import CONTROL_DT
from sim.vec_env import EnvLayout

SEED = 20
CASES_PER_TOPIC = 1000
DIAGNOSTICS_PERIOD_S = 0.01
"""How often the nodes publish their figures: the test waits for them after every burst."""
KEY = bytes(range(32))
"""The run's weights key (PRECONTROL_WEIGHTS_KEY of the nodes)."""
TASK = "FrankaReach"
LAYOUT = EnvLayout.of(EnvConfig(task=TASK, image_size=0))
NUM_ENVS = 2
EMBED_DIM = 16
ENCODER = "random"
PIXEL_SPEC = ActorCriticSpec(
    "pixels", LAYOUT.action_dim, embed_dim=EMBED_DIM, proprio_dim=LAYOUT.proprio_dim, hidden_sizes=(32, 32)
)
PIXEL_CONFIG = {"actor_critic": dataclasses.asdict(PIXEL_SPEC), "task": TASK, "encoder": ENCODER}
MAP_SPEC = dataclasses.replace(PIXEL_SPEC, pooling="map", num_tokens=4)
"""A policy that pools 4 patch tokens itself: its actor reads TokenBatch."""

"""The config the learner publishes with such weights."""
NON_FINITE = (np.nan, np.inf, -np.inf)


def pick(rng, options: list):
    """One of `options` (of any type: numpy's choice wants them to make an array)."""
    return options[int(rng.integers(len(options)))]


def malformed(topic: str) -> str:
    return f"malformed/{topic}"


@dataclass
class Topic:
    """One subscribed topic of the node under test, as the test drives it."""

    name: str
    publisher: Publisher
    accounts: tuple[str, ...]
    """The figures (counters, gauges) that together count every message the node received on the topic."""
    room: int
    """Messages that may wait for the node at a time: fewer than its subscription's depth, which a reliable
    keep-last reader overwrites from the oldest when it is full."""
    sent: int = 0
    cases: int = 0
    seconds: float = 0.0
    unsendable: int = 0
    """Bytes Fast DDS refused to send (a bad encapsulation header): never sent."""


Case = list[tuple[Topic, bytes]]
"""The messages of one case, in order, with the topic each goes to."""


class Driver(InProcessNode):
    """The test's side: publishes to the node under test and keeps the newest diagnostics figures of `source`."""

    spin_step = 0.005

    def __init__(self, source: str):
        super().__init__("graph_fuzz")
        self.source = source
        self.figures: dict[str, float] = {}
        self.heard = False
        """Whether figures of `source` came at all (a node that has counted nothing sends none)."""
        self.topics: list[Topic] = []
        """Every topic the test publishes to the node on."""
        self.node.create_subscription(TrainingMetrics, METRICS, self.on_metrics, METRICS_QOS)

    def on_metrics(self, msg: TrainingMetrics) -> None:
        if msg.source == self.source:
            self.figures, self.heard = read_metrics(msg), True

    def topic(self, msg_type, name: str, qos, accounts: tuple[str, ...]) -> Topic:
        room = max(1, qos.depth - 2)
        self.topics.append(Topic(name, self.node.create_publisher(msg_type, name, qos), accounts, room))
        return self.topics[-1]

    def count(self, topic: Topic) -> int:
        return round(sum(self.figures.get(name, 0.0) for name in topic.accounts))

    def wait_ready(self, process, log: Path, timeout: float = 120) -> None:
        """Until the node publishes its figures and subscribes every topic."""
        up = self.spin_until(
            lambda: (
                process.poll() is not None
                or (self.heard and all(t.publisher.get_subscription_count() for t in self.topics))
            ),
            timeout,
        )
        assert up and process.poll() is None, log.read_text()[-5000:]

    def send(self, case: Case) -> None:
        for topic, data in case:
            try:
                topic.publisher.publish(data)
            except RCLError:  # Fast DDS refuses some bytes itself: never sent
                topic.unsendable += 1
                continue
            topic.sent += 1

    def wait_room(self, process, log: Path, case: Case, timeout: float = 20) -> None:
        """Until the node has room for the messages of `case` on each topic: the figures (a snapshot of the past)
        account for enough of what was sent. Fails on a death or a hang."""
        needs = {id(topic): sum(t is topic for t, _ in case) for topic, _ in case}

        def room() -> bool:
            return all(t.sent - self.count(t) + needs.get(id(t), 0) <= t.room for t in self.topics)

        done = self.spin_until(lambda: process.poll() is not None or room(), timeout)
        assert process.poll() is None, f"the node died: {log.read_text()[-5000:]}"
        assert done, f"no room after {timeout} s: {[(t.name, self.count(t), t.sent) for t in self.topics]}"

    def wait_accounted(self, process, log: Path, timeout: float = 20) -> None:
        """Until the node's figures account for every message sent; fails on a death, a hang (not all counted in
        time) or a count above what was sent."""
        done = self.spin_until(
            lambda: process.poll() is not None or all(self.count(t) >= t.sent for t in self.topics), timeout
        )
        assert process.poll() is None, f"the node died: {log.read_text()[-5000:]}"
        counts = {t.name: (self.count(t), t.sent) for t in self.topics}
        assert done, f"(counted, sent) after {timeout} s: {counts}; figures {self.figures}"
        assert all(counted == sent for counted, sent in counts.values()), (counts, self.figures)


SYNC_EVERY = 50
"""Cases between two waits until the node has accounted for every message (and the test's model of its state
follows it again)."""


def fuzz(
    driver: Driver,
    process,
    log: Path,
    targets: list[Topic],
    make_case: Callable[[Topic], Case],
    sync: Callable[[], None] = lambda: None,
) -> None:
    """CASES_PER_TOPIC cases on each of `targets` in turn. Each case goes out once the node has room for it
    (Driver.wait_room); every SYNC_EVERY cases, and at the end, the node must account for every message sent so
    far (the targets' and the other topics' that cases also sent), and sync() then updates the cases' model of the
    node."""
    for target in targets:
        started, made = time.monotonic(), 0
        while target.cases < CASES_PER_TOPIC:
            case = make_case(target)
            driver.wait_room(process, log, case)
            before = target.sent
            driver.send(case)
            target.cases += target.sent > before
            made += 1
            if made % SYNC_EVERY == 0:
                driver.wait_accounted(process, log)
                sync()
        driver.wait_accounted(process, log)
        target.seconds = time.monotonic() - started


def start_node(module: str, tmp_path: Path, *ros_args: str):
    """One graph node process with the run's key and run directory -> (process, its log)."""
    log = tmp_path / f"{module}.log"
    env = {"PRECONTROL_RUN_DIR": str(tmp_path / "run"), "PRECONTROL_WEIGHTS_KEY": KEY.hex()}
    return start([sys.executable, "-m", f"nodes.{module}", "--ros-args", *ros_args], log, env), log


def params(**values) -> list[str]:
    return [a for name, value in values.items() for a in ("-p", f"{name}:={json.dumps(value)}")]


def stop_node(process, log: Path) -> None:
    """SIGINT: the node must end as a stopped node does (128 + SIGINT), without a traceback in its log."""
    code = stop(process)
    text = log.read_text()
    assert code == 128 + signal.SIGINT and "Traceback" not in text, (code, text[-5000:])


def report(node: str, topics: list[Topic], started: float, figures: dict) -> None:
    cases = {
        t.name: {"cases": t.cases, "messages": t.sent, "refused_by_dds": t.unsendable, "seconds": round(t.seconds, 1)}
        for t in topics
    }
    print(f"fuzz {node}: {cases} in {time.monotonic() - started:.1f} s; figures {figures}")


def stamped(msg, ns: int):
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10**9)
    return msg


# --- sim node: ActionBatch ------------------------------------------------------------------------------------------
def good_actions(sequence: int, rng, num_envs=NUM_ENVS, action_dim=LAYOUT.action_dim) -> ActionBatch:
    actions = rng.uniform(-1, 1, (num_envs, action_dim)).astype(np.float32)
    return action_batch_msg(sequence, int(rng.integers(0, 2**63)), actions)


class SimCases:
    """ActionBatch cases; `sequence`: the step the sim waits for (actions_applied so far)."""

    def __init__(self, rng, actions: Topic):
        self.rng, self.actions, self.sequence = rng, actions, 0

    def case(self, target: Topic) -> Case:
        rng, s = self.rng, self.sequence
        msg = good_actions(s, rng)
        kind = rng.integers(12)
        if kind == 0:
            msg = good_actions(s, rng, num_envs=int(rng.choice([0, 1, 3, 64])))
        elif kind == 1:
            msg = good_actions(s, rng, action_dim=int(rng.choice([0, 1, LAYOUT.action_dim - 1, LAYOUT.action_dim + 1])))
        elif kind == 2:
            msg.actions = msg.actions[: int(rng.integers(0, len(msg.actions)))]
        elif kind == 3:
            msg.actions.extend(rng.standard_normal(int(rng.integers(1, 50))).astype(np.float32).tolist())
        elif kind == 4:
            msg.actions[int(rng.integers(len(msg.actions)))] = float(rng.choice(NON_FINITE))
        elif kind == 5:  # an old step's actions, or ones for a step not yet sent
            msg.sequence = int(rng.integers(0, s)) if s and rng.random() < 0.5 else int(rng.integers(s + 1, 2**63))
        elif kind == 6:  # the right step, then the same actions again
            self.sequence += 1
            return [(self.actions, serialize_message(msg))] * 2
        elif kind == 7:
            msg.num_envs, msg.action_dim = int(rng.integers(2**16, 2**32)), int(rng.integers(2**16, 2**32))
        elif kind == 8:
            msg.num_envs, msg.action_dim, msg.actions = 0, 0, []
        elif kind == 9:  # out of range: clipped to [-1, 1] and applied; beyond the fields' bound: malformed
            value = pick(rng, [7.0, -MAX_MAGNITUDE, 1e7, -3e38])
            msg.actions = [value] * len(msg.actions)
            self.sequence += abs(value) <= MAX_MAGNITUDE
        elif kind == 10:
            return [(self.actions, mutate(serialize_message(msg), rng))]
        else:
            self.sequence += 1  # good actions
        return [(self.actions, serialize_message(msg))]


@pytest.mark.timeout(180)
def test_sim_node_counts_every_malformed_action_batch(tmp_path):
    started = time.monotonic()
    process, log = start_node(
        "sim_node",
        tmp_path,
        "-r",
        "__ns:=/fuzz_sim",
        *params(
            task=TASK,
            num_envs=NUM_ENVS,
            image_size=0,
            send_state=True,
            publish_views=False,
            step_timeout_s=1.0,
            diagnostics_period_s=DIAGNOSTICS_PERIOD_S,
        ),
    )
    with Driver("fuzz_sim_sim") as driver:
        steps: list[EnvStep] = []
        driver.node.create_subscription(EnvStep, "/fuzz_sim/env_step", steps.append, STEP_QOS)
        actions = driver.topic(
            ActionBatch,
            "/fuzz_sim/actions",
            STEP_QOS,
            (malformed("/fuzz_sim/actions"), "counters/action_mismatches", "counters/actions_applied"),
        )
        try:
            driver.wait_ready(process, log)
            cases = SimCases(np.random.default_rng(SEED), actions)

            def resync():
                cases.sequence = round(driver.figures.get("counters/actions_applied", 0))

            fuzz(driver, process, log, [actions], cases.case, sync=resync)
            figures = dict(driver.figures)
            assert figures[malformed("/fuzz_sim/actions")] >= 0.4 * CASES_PER_TOPIC, figures
            assert figures["counters/action_mismatches"] >= 100 and figures["counters/actions_applied"] >= 100

            # Good input afterwards: the actions of the step it waits for make the next step.
            sequence = round(figures["counters/actions_applied"])
            steps.clear()
            driver.send([(actions, serialize_message(good_actions(sequence, cases.rng)))])
            assert driver.spin_until(lambda: any(s.sequence == sequence + 1 for s in steps), 10), "no next step"
        finally:
            stop_node(process, log)
    report("sim", [actions], started, figures)


# --- encoder node: ImageBatch ---------------------------------------------------------------------------------------
CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}


def image(rng, height: int = 24, width: int = 32, encoding: str = "rgb8", padding: int = 0) -> Image:
    step = width * CHANNELS.get(encoding, 3) + padding
    return Image(
        height=height, width=width, encoding=encoding, step=step, data=rng.bytes(step * height) if height else b""
    )


class EncoderCases:
    """ImageBatch cases for one sim namespace."""

    def __init__(self, rng, images: Topic):
        self.rng, self.images, self.sequence = rng, images, 0

    def batch(self, images: list[Image]) -> ImageBatch:
        self.sequence += 1
        msg = ImageBatch(sequence=self.sequence, images=images)
        return stamped(msg, time.time_ns())

    def case(self, target: Topic) -> Case:
        rng = self.rng
        good = [image(rng) for _ in range(NUM_ENVS)]
        msg = self.batch(good)
        kind = rng.integers(14)
        if kind == 0:  # every supported encoding is answered
            encoding = str(rng.choice(list(CHANNELS)))
            msg.images = [image(rng, encoding=encoding) for _ in range(NUM_ENVS)]
        elif kind == 1:  # padded rows are answered
            msg.images = [image(rng, padding=int(rng.integers(1, 9))) for _ in range(NUM_ENVS)]
        elif kind == 2:  # any size is answered (cropped and resized)
            height, width = int(rng.integers(1, 80)), int(rng.integers(1, 80))
            msg.images = [image(rng, height, width) for _ in range(NUM_ENVS)]
        elif kind == 3:  # stale, duplicated, out-of-order and future sequences and stamps are the actor's to judge
            msg.sequence = pick(rng, [0, self.sequence - 1, self.sequence, 2**64 - 1])
            stamped(msg, pick(rng, [0, time.time_ns() - 10**12, time.time_ns() + 10**15]))
        elif kind == 4:
            encoding = str(rng.choice(["16UC1", "yuv422", "", "RGB8", "rgb16", "bayer_rggb8", "rgb8\0"]))
            msg.images[int(rng.integers(NUM_ENVS))].encoding = encoding
        elif kind == 5:
            msg.images[int(rng.integers(NUM_ENVS))].step = int(rng.integers(0, 32 * 3))
        elif kind == 6:
            bad = msg.images[int(rng.integers(NUM_ENVS))]
            bad.data = bytes(bad.data)[: int(rng.integers(0, len(bad.data)))]
        elif kind == 7:
            bad = msg.images[int(rng.integers(NUM_ENVS))]
            bad.data = bytes(bad.data) + rng.bytes(int(rng.integers(1, 300)))
        elif kind == 8:  # zero-size images
            shape = (0, 32) if rng.random() < 0.5 else (24, 0)
            msg.images = [image(rng, *shape) for _ in range(NUM_ENVS)]
        elif kind == 9:
            msg.images = []
        elif kind == 10:
            msg.images = [image(rng, 24, 32), image(rng, int(rng.integers(1, 24)), 32)]
        elif kind == 11:
            bad = msg.images[int(rng.integers(NUM_ENVS))]
            bad.height, bad.width, bad.step = (
                int(rng.integers(2**20, 2**32)),
                int(rng.integers(2**20, 2**30)),
                2**32 - 1,
            )
        elif kind == 12:
            return [(self.images, mutate(serialize_message(msg), rng))]
        return [(self.images, serialize_message(msg))]


@pytest.mark.timeout(180)
def test_encoder_node_counts_every_malformed_image_batch(tmp_path):
    started = time.monotonic()
    process, log = start_node(
        "encoder_node",
        tmp_path,
        *params(
            encoder=ENCODER, sim_namespaces=["/fuzz_enc"], max_wait_s=0.005, diagnostics_period_s=DIAGNOSTICS_PERIOD_S
        ),
    )
    with Driver("encoder") as driver:
        answers: list[EmbeddingBatch] = []
        driver.node.create_subscription(EmbeddingBatch, "/fuzz_enc/embeddings", answers.append, STEP_QOS)
        images = driver.topic(
            ImageBatch,
            "/fuzz_enc/images",
            STEP_QOS,
            (malformed("/fuzz_enc/images"), "counters/embedding_batches", "counters/stale_batches"),
        )
        try:
            driver.wait_ready(process, log)
            cases = EncoderCases(np.random.default_rng(SEED), images)
            fuzz(driver, process, log, [images], cases.case)
            figures = dict(driver.figures)
            assert figures[malformed("/fuzz_enc/images")] >= 0.4 * CASES_PER_TOPIC, figures
            assert figures["counters/embedding_batches"] >= 0.2 * CASES_PER_TOPIC, figures
            assert driver.spin_until(lambda: len(answers) == figures["counters/embedding_batches"], 5)
            assert all(np.isfinite(np.frombuffer(a.data, np.float32)).all() for a in answers)

            # Good input afterwards: a batch is answered with its sequence, one embedding per image.
            good = cases.batch([image(cases.rng, 64, 64) for _ in range(NUM_ENVS)])
            driver.send([(images, serialize_message(good))])
            assert driver.spin_until(lambda: answers[-1].sequence == good.sequence, 10), "no answer"
            assert (answers[-1].num_envs, answers[-1].encoder) == (NUM_ENVS, ENCODER)
        finally:
            stop_node(process, log)
    report("encoder", [images], started, figures)


@pytest.mark.timeout(120)
def test_encoder_node_with_token_output_answers_with_the_patch_tokens_in_half_precision(tmp_path):
    """output:=tokens: each ImageBatch is answered on <ns>/tokens with its sequence and the encoder's patch tokens,
    in env order and without the CLS token, as the same encoder makes them offline, rounded to half precision."""
    from learner.vision.encoder import load_encoder  # torch's ViT: only this test needs it here

    ns = "/tok_enc"
    process, log = start_node(
        "encoder_node",
        tmp_path,
        *params(
            encoder=ENCODER,
            sim_namespaces=[ns],
            output="tokens",
            precision="fp32",  # on every CPU: the comparison below is with fp32's tokens
            diagnostics_period_s=DIAGNOSTICS_PERIOD_S,
        ),
    )
    with Driver("encoder") as driver:
        answers: list[TokenBatch] = []
        driver.node.create_subscription(TokenBatch, f"{ns}/tokens", answers.append, STEP_QOS)
        images = driver.topic(
            ImageBatch, f"{ns}/images", STEP_QOS, (malformed(f"{ns}/images"), "counters/embedding_batches")
        )
        try:
            driver.wait_ready(process, log)
            cases = EncoderCases(np.random.default_rng(SEED), images)
            good = cases.batch([image(cases.rng, 64, 64) for _ in range(3)])
            driver.send([(images, serialize_message(good))])
            assert driver.spin_until(lambda: bool(answers), 20), log.read_text()[-3000:]
        finally:
            stop_node(process, log)
    answer = answers[-1]
    pixels = np.stack([np.frombuffer(bytes(i.data), np.uint8).reshape(64, 64, 3) for i in good.images])
    expected = load_encoder(ENCODER, precision="fp32").encode_tokens(pixels)[:, 1:]
    assert (answer.sequence, answer.encoder, answer.num_envs, answer.num_tokens) == (good.sequence, ENCODER, 3, 64)
    np.testing.assert_allclose(read_token_batch(answer), expected, rtol=2**-10, atol=1e-4)


# --- actor node: EnvStep, EmbeddingBatch, PolicyWeights -------------------------------------------------------------
def weights_msg(version: int, spec: ActorCriticSpec = PIXEL_SPEC, state_dict=None, config=None) -> PolicyWeights:
    torch.manual_seed(version)
    state_dict = ActorCritic(spec).state_dict() if state_dict is None else state_dict
    config = {**PIXEL_CONFIG, "actor_critic": dataclasses.asdict(spec)} if config is None else config
    return stamped(pack_weights(state_dict, version, KEY, config), time.time_ns())


class ActorCases:
    """EnvStep, frame (EmbeddingBatch, or TokenBatch for a token-pooling `spec`) and PolicyWeights cases for one
    actor (pixels). The test plays its sim node (stamps from `epoch_ns`, one incarnation of it) and its encoder;
    `next` is the sequence of the next good step."""

    def __init__(self, rng, steps: Topic, frames: Topic, weights: Topic, spec: ActorCriticSpec = PIXEL_SPEC):
        self.rng, self.steps, self.frames, self.weights, self.spec = rng, steps, frames, weights, spec
        self.tokens = spec.pooling in TOKEN_POOLINGS
        self.epoch_ns, self.next = time.time_ns(), 0
        self.version = 1
        """The weights version the actor holds."""
        self.genuine = {self.version}
        """Versions of the weights sent unchanged where it matters (a flipped byte of the unsigned stamp leaves
        weights genuine): the only ones the actor may act with."""
        self.template = ActorCritic(PIXEL_SPEC).state_dict()

    def step(self, sequence: int, num_envs: int = NUM_ENVS, proprio_dim: int = LAYOUT.proprio_dim) -> EnvStep:
        rng, n = self.rng, num_envs
        msg = env_step_msg(
            EnvStepArrays(
                sequence=sequence,
                reward=rng.standard_normal(n).astype(np.float32),
                done=rng.random(n) < 0.1,
                timeout=np.zeros(n, bool),
                success=rng.random(n) < 0.5,
                proprio=rng.standard_normal((n, proprio_dim)).astype(np.float32),
                state=np.zeros((n, 0), np.float32),
                episode_return=rng.standard_normal(n).astype(np.float32),
                episode_length=rng.integers(0, 200, n).astype(np.uint32),
                episode_success=rng.random(n) < 0.5,
            )
        )
        return stamped(msg, self.epoch_ns + round(sequence * CONTROL_DT * 1e9))

    def frame(
        self, sequence: int, num_envs: int = NUM_ENVS, dim: int = EMBED_DIM, num_tokens: int | None = None
    ) -> EmbeddingBatch | TokenBatch:
        stamp = self.epoch_ns + round(sequence * CONTROL_DT * 1e9)
        if self.tokens:
            shape = (num_envs, self.spec.num_tokens if num_tokens is None else num_tokens, dim)
            tokens = self.rng.standard_normal(shape).astype(np.float32)
            return stamped(token_batch_msg(sequence, tokens, ENCODER), stamp)
        data = self.rng.standard_normal((num_envs, dim)).astype(np.float32)
        return stamped(embedding_batch_msg(sequence, data, ENCODER), stamp)

    def non_finite(self) -> float | int:
        """A NaN or infinity as the frame's data field holds it (half-precision bit patterns for tokens)."""
        return pick(self.rng, [0x7E00, 0x7C00, 0xFC00] if self.tokens else list(NON_FINITE))

    def pair(self, sequence: int | None = None) -> Case:
        """A good step and its frame: answered."""
        sequence = self.next if sequence is None else sequence
        self.next = sequence + 1
        return [
            (self.steps, serialize_message(self.step(sequence))),
            (self.frames, serialize_message(self.frame(sequence))),
        ]

    def case(self, target: Topic) -> Case:
        if target is self.steps:
            return self.step_case()
        if target is self.frames:
            return self.frame_case()
        return [(self.weights, self.weights_case())]

    def step_case(self) -> Case:
        rng, s = self.rng, self.next
        msg = self.step(s)
        kind = rng.integers(16)
        if kind == 0:
            msg = self.step(s, proprio_dim=int(rng.choice([0, 1, LAYOUT.proprio_dim - 1, LAYOUT.proprio_dim + 7])))
        elif kind in (1, 2, 3):  # a float field truncated, extended, or with a non-finite value
            name = str(rng.choice(["reward", "proprio", "episode_return"]))
            values = getattr(msg, name)
            if kind == 1:
                setattr(msg, name, values[: int(rng.integers(0, len(values)))])
            elif kind == 2:
                values.extend([0.5] * int(rng.integers(1, 40)))
            else:
                values[int(rng.integers(len(values)))] = float(rng.choice(NON_FINITE))
        elif kind == 4:
            name = str(rng.choice(["done", "timeout", "success", "episode_success"]))
            setattr(msg, name, [True] * int(rng.choice([0, 1, 3, 100])))
        elif kind == 5:
            msg.episode_length = msg.episode_length[:1] if rng.random() < 0.5 else []
        elif kind == 6:  # no envs at all, with a frame of no envs
            empty = self.step(s, num_envs=0)
            return [
                (self.steps, serialize_message(empty)),
                (self.frames, serialize_message(self.frame(s, num_envs=0))),
            ]
        elif kind == 7:
            msg.num_envs = int(rng.integers(3, 2**32))
        elif kind == 8:
            msg.state_dim = int(rng.integers(1, 100))  # and no state values
        elif kind == 9:  # the step just answered, again
            return [*self.pair(), (self.steps, serialize_message(self.step(s)))]
        elif kind == 10:  # a step older than the one just answered
            return [*self.pair(s + 1), (self.steps, serialize_message(self.step(int(rng.integers(0, s + 1)))))]
        elif kind == 11:  # sent twice while it waits for its frame
            self.next = s + 1
            return [
                (self.steps, serialize_message(msg)),
                (self.steps, serialize_message(msg)),
                (self.frames, serialize_message(self.frame(s))),
            ]
        elif kind == 12:  # a future step, with its frame: answered (the chunk in progress is discarded)
            return self.pair(s + int(rng.integers(2, 10**6)))
        elif kind == 13:  # a restarted sim node (another stamp epoch, also zero or far off): answered
            self.epoch_ns = pick(rng, [0, time.time_ns(), time.time_ns() + 10**17, int(rng.integers(0, 2**60))])
            return self.pair(pick(rng, [0, int(rng.integers(0, 2**24))]))
        elif kind == 14:  # a step whose frame is lost: the next one is answered
            return [(self.steps, serialize_message(msg)), *self.pair(s + 1)]
        else:
            return [(self.steps, mutate(serialize_message(msg), rng))]
        return [(self.steps, serialize_message(msg))]

    def frame_case(self) -> Case:
        rng, s = self.rng, self.next
        msg = self.frame(s)
        kind = rng.integers(13)
        step = (self.steps, serialize_message(self.step(s)))
        if kind == 0:
            msg.encoder = str(rng.choice(["", "default", "random ", "RANDOM", "/tmp/encoder.pt"]))
        elif kind == 1:
            if self.tokens and rng.random() < 0.5:
                msg = self.frame(s, num_tokens=int(rng.choice([0, 1, self.spec.num_tokens - 1, 64])))
            else:
                msg = self.frame(s, dim=int(rng.choice([0, 1, EMBED_DIM - 1, EMBED_DIM + 1, 768])))
        elif kind == 2:
            msg.data = msg.data[: int(rng.integers(0, len(msg.data)))]
        elif kind == 3:
            msg.data.extend([0x3400 if self.tokens else 0.25] * int(rng.integers(1, 40)))
        elif kind == 4:
            msg.data[int(rng.integers(len(msg.data)))] = self.non_finite()
        elif kind == 5:  # the frame of a step already answered
            return [*self.pair(), (self.frames, serialize_message(self.frame(int(rng.integers(0, s + 1)))))]
        elif kind == 6:  # two frames of one step before the step: the later one is used
            self.next = s + 1
            return [(self.frames, serialize_message(msg)), (self.frames, serialize_message(msg)), step]
        elif kind == 7:  # a frame of a future step, alone: it waits, then goes stale
            msg = self.frame(s + int(rng.integers(1, 20)))
        elif kind == 8:  # a frame for another number of envs than its step
            self.next = s + 1
            msg = self.frame(s, num_envs=int(rng.choice([0, 1, 3])))
            return [step, (self.frames, serialize_message(msg))]
        elif kind == 9:
            msg.num_envs = int(rng.integers(3, 2**32))
        elif kind == 10:  # a frame of another sim incarnation, alone
            stamped(msg, int(rng.integers(0, 2**60)))
        elif kind == 11:
            return [(self.frames, mutate(serialize_message(msg), rng))]
        else:  # its step, with a frame that holds a non-finite value: the step waits, then is unanswered
            self.next = s + 1
            msg.data[0] = self.non_finite()
            return [step, (self.frames, serialize_message(msg))]
        return [(self.frames, serialize_message(msg))]

    def weights_case(self) -> bytes:
        """Weights the actor must not take."""
        rng = self.rng
        newer = self.version + int(rng.integers(1, 1000))
        kind = rng.integers(14)
        if kind == 0:
            msg = weights_msg(newer, state_dict=self.template)
            msg.signature = rng.bytes(int(rng.choice([0, 16, 31, 32, 33, 64])))
        elif kind == 1:  # signed with another key
            msg = pack_weights(self.template, newer, rng.bytes(32), PIXEL_CONFIG)
        elif kind in (2, 3, 4):  # changed after signing: payload, config or version
            msg = weights_msg(newer, state_dict=self.template)
            if kind == 2:
                payload = bytearray(msg.payload)
                payload[int(rng.integers(len(payload)))] ^= 1 << int(rng.integers(8))
                msg.payload = bytes(payload)
            elif kind == 3:
                msg.config = msg.config.replace('"pixels"', '"oracle"')
            else:
                msg.version = newer + 1
        elif kind == 5:
            msg = weights_msg(newer, state_dict=self.template)
            msg.format = str(rng.choice(["", "pickle", "torch", "SAFETENSORS"]))
        elif kind == 6:  # genuine but not newer: replayed or stale
            msg = weights_msg(int(rng.integers(0, self.version + 1)), state_dict=self.template)
        elif kind == 7:  # signed, but not readable
            msg = weights_msg(newer, state_dict=self.template)
            config = msg.config if rng.random() < 0.5 else "{not json"
            payload = rng.bytes(int(rng.integers(0, 200))) if config == msg.config else bytes(msg.payload)
            msg = pack_weights({}, newer, KEY)
            msg.config, msg.payload = config, payload
            msg.signature = resign(msg)
        elif kind == 8:  # signed, with a config that describes no policy
            config = pick(
                rng, [{}, {"actor_critic": {}}, {"actor_critic": {**dataclasses.asdict(PIXEL_SPEC), "action_dim": 0}}]
            )
            msg = weights_msg(newer, state_dict=self.template, config=config)
        elif kind == 9:  # signed, for another kind of observation
            oracle = ActorCriticSpec("oracle", LAYOUT.action_dim, state_dim=LAYOUT.state_dim, hidden_sizes=(32, 32))
            msg = weights_msg(newer, spec=oracle)
        elif kind == 10:  # signed, tensors of other shapes
            other = dataclasses.replace(PIXEL_SPEC, embed_dim=int(rng.choice([1, 8, 17])))
            msg = weights_msg(newer, state_dict=ActorCritic(other).state_dict())
        elif kind == 11:  # signed, a tensor missing or one too many
            state_dict = dict(self.template)
            if rng.random() < 0.5:
                state_dict.pop(str(rng.choice(list(state_dict))))
            else:
                state_dict["extra.weight"] = torch.zeros(3)
            msg = weights_msg(newer, state_dict=state_dict)
        elif kind == 12:  # signed, a non-finite value
            state_dict = {name: tensor.clone() for name, tensor in self.template.items()}
            tensor = state_dict[str(rng.choice([n for n, t in state_dict.items() if t.numel()]))]
            tensor.view(-1)[int(rng.integers(tensor.numel()))] = float(rng.choice(NON_FINITE))
            msg = weights_msg(newer, state_dict=state_dict)
        else:
            self.genuine.add(newer)
            return mutate(serialize_message(weights_msg(newer, state_dict=self.template)), rng)
        return serialize_message(msg)


def resign(msg: PolicyWeights) -> bytes:
    """The run key's signature of msg as it is now (pack_weights signs only what it makes itself)."""
    return _signature(KEY, msg.version, msg.format, msg.config, bytes(msg.payload))


def start_actor(tmp_path: Path, ns: str, actor_id: str):
    """An actor node process for pixels in namespace `ns`, chunks of 4 steps -> (process, its log)."""
    return start_node(
        "actor_node",
        tmp_path,
        "-r",
        f"__ns:={ns}",
        *params(actor_id=actor_id, obs_kind="pixels", horizon=4, diagnostics_period_s=DIAGNOSTICS_PERIOD_S),
    )


def step_topic(driver: Driver, ns: str) -> Topic:
    """The actor's EnvStep topic, with the figures that account for every step it receives."""
    return driver.topic(
        EnvStep,
        f"{ns}/env_step",
        STEP_QOS,
        (
            malformed(f"{ns}/env_step"),
            "counters/duplicate_steps",
            "counters/stale_steps",
            "counters/unanswered_steps",
            "counters/steps_answered",
            "gauges/steps_waiting",
        ),
    )


@pytest.mark.timeout(240)
def test_actor_node_counts_every_malformed_step_frame_and_weights(tmp_path):
    started = time.monotonic()
    ns = "/fuzz_act"
    process, log = start_actor(tmp_path, ns, "fuzz_actor")
    with Driver("fuzz_actor") as driver:
        answers: list[ActionBatch] = []
        driver.node.create_subscription(ActionBatch, f"{ns}/actions", answers.append, STEP_QOS)
        steps = step_topic(driver, ns)
        embeddings = driver.topic(
            EmbeddingBatch,
            f"{ns}/embeddings",
            STEP_QOS,
            (
                malformed(f"{ns}/embeddings"),
                "counters/stale_frames",
                "counters/steps_answered",
                "gauges/frames_waiting",
            ),
        )
        weights = driver.topic(
            PolicyWeights,
            POLICY_WEIGHTS,
            WEIGHTS_QOS,
            (
                malformed(POLICY_WEIGHTS),
                "counters/weights_rejected",
                "counters/weights_applied",
                "counters/weights_superseded",
                "gauges/weights_waiting",
            ),
        )
        try:
            driver.wait_ready(process, log)
            cases = ActorCases(np.random.default_rng(SEED), steps, embeddings, weights)
            driver.send([(weights, serialize_message(weights_msg(cases.version)))])
            driver.wait_accounted(process, log)
            assert driver.figures["counters/weights_applied"] == 1
            fuzz(driver, process, log, [steps, embeddings], cases.case)
            fuzz(driver, process, log, [weights], cases.case)
            figures = dict(driver.figures)
            for name, least in (
                (malformed(f"{ns}/env_step"), 0.4),
                (malformed(f"{ns}/embeddings"), 0.4),
                ("counters/weights_rejected", 0.8),
                ("counters/steps_answered", 0.4),
                ("counters/stale_frames", 0.05),
                ("counters/duplicate_steps", 0.05),
                ("counters/stale_steps", 0.03),
                ("counters/unanswered_steps", 0.03),
            ):
                assert figures.get(name, 0) >= least * CASES_PER_TOPIC, (name, figures)
            assert {a.policy_version for a in answers} <= cases.genuine

            # Good input afterwards: newer weights are taken at the next chunk boundary, and steps are answered.
            newest = max(cases.genuine) + 1
            driver.send([(weights, serialize_message(weights_msg(newest)))])
            for _ in range(10):
                driver.send(cases.pair())
                driver.wait_accounted(process, log)
            assert driver.spin_until(lambda: answers[-1].sequence == cases.next - 1, 5)
            assert answers[-1].policy_version == newest
        finally:
            stop_node(process, log)
    report("actor", driver.topics, started, figures)


@pytest.mark.timeout(120)
def test_token_pooling_actor_node_counts_every_malformed_step_and_token_frame(tmp_path):
    """An actor holding a policy that pools patch tokens (MAP) reads TokenBatch frames: the same cases as the
    embedding actor's frames, in half precision, plus token counts that do not fit; an EmbeddingBatch is then a
    frame of the kind the policy does not read, counted as malformed."""
    started = time.monotonic()
    ns = "/fuzz_tok"
    process, log = start_actor(tmp_path, ns, "fuzz_token_actor")
    with Driver("fuzz_token_actor") as driver:
        answers: list[ActionBatch] = []
        driver.node.create_subscription(ActionBatch, f"{ns}/actions", answers.append, STEP_QOS)
        steps = step_topic(driver, ns)
        frame_accounts = ("counters/stale_frames", "counters/steps_answered", "gauges/frames_waiting")
        tokens = driver.topic(TokenBatch, f"{ns}/tokens", STEP_QOS, (malformed(f"{ns}/tokens"), *frame_accounts))
        # Every EmbeddingBatch is malformed to this actor; the frame figures are the tokens'.
        embeddings = driver.topic(EmbeddingBatch, f"{ns}/embeddings", STEP_QOS, (malformed(f"{ns}/embeddings"),))
        weights = driver.topic(
            PolicyWeights, POLICY_WEIGHTS, WEIGHTS_QOS, (malformed(POLICY_WEIGHTS), "counters/weights_applied")
        )
        try:
            driver.wait_ready(process, log)
            cases = ActorCases(np.random.default_rng(SEED), steps, tokens, weights, spec=MAP_SPEC)
            driver.send([(weights, serialize_message(weights_msg(cases.version, spec=MAP_SPEC)))])
            driver.wait_accounted(process, log)
            assert driver.figures["counters/weights_applied"] == 1
            fuzz(driver, process, log, [steps, tokens], cases.case)
            driver.send([(embeddings, serialize_message(embedding_batch_msg(cases.next, np.zeros((2, 16)), ENCODER)))])
            driver.wait_accounted(process, log)
            figures = dict(driver.figures)
            assert figures[malformed(f"{ns}/embeddings")] == 1, figures
            for name, least in (
                (malformed(f"{ns}/env_step"), 0.4),
                (malformed(f"{ns}/tokens"), 0.4),
                ("counters/steps_answered", 0.4),
                ("counters/stale_frames", 0.05),
            ):
                assert figures.get(name, 0) >= least * CASES_PER_TOPIC, (name, figures)
            # Good input afterwards: a step and its tokens are answered.
            driver.send(cases.pair())
            driver.wait_accounted(process, log)
            assert driver.spin_until(lambda: answers[-1].sequence == cases.next - 1, 5)
        finally:
            stop_node(process, log)
    report("token actor", driver.topics, started, figures)


# --- learner node: RolloutChunk -------------------------------------------------------------------------------------
HORIZON = 4
ROLLOUT_FIELDS = ("obs", "actions", "log_probs", "values", "rewards", "dones", "timeouts", "last_obs", "last_values")
EPISODE_FIELDS = ("episode_returns", "episode_lengths", "episode_successes")


class LearnerCases:
    """RolloutChunk cases for an oracle learner; `version`: the newest weights version it published."""

    def __init__(self, rng, rollouts: Topic):
        self.rng, self.rollouts, self.version = rng, rollouts, 0

    def chunk(self, policy_version: int, steps: int = HORIZON, envs: int = NUM_ENVS) -> RolloutChunk:
        rng, t, n, s, a = self.rng, steps, envs, LAYOUT.state_dim, LAYOUT.action_dim
        episodes = int(rng.integers(0, 3))

        def normal(*shape):
            return rng.standard_normal(shape).astype(np.float32)

        return rollout_msg(
            Rollout(
                actor_id="fuzz",
                policy_version=policy_version,
                first_sequence=int(rng.integers(0, 2**40)),
                obs={"state": normal(t, n, s)},
                actions=normal(t, n, a),
                log_probs=-np.abs(normal(t, n)) - 5,
                values=normal(t, n),
                rewards=normal(t, n),
                dones=(rng.random((t, n)) < 0.1).astype(np.float32),
                timeouts=np.zeros((t, n), np.float32),
                last_obs={"state": normal(n, s)},
                last_values=normal(n),
                episode_returns=normal(episodes),
                episode_lengths=rng.integers(1, 200, episodes).astype(np.float32),
                episode_successes=(rng.random(episodes) < 0.5).astype(np.float32),
            )
        )

    def case(self, target: Topic) -> Case:
        rng, v = self.rng, self.version
        msg = self.chunk(max(0, v - int(rng.integers(0, 3))))
        kind = rng.integers(16)
        if kind == 0:  # from a version the learner never published
            msg.policy_version = v + int(rng.integers(1, 2**40))
        elif kind == 1:  # lagging too far behind (while the learner is still young: unknown instead)
            msg.policy_version = int(rng.integers(0, v - 2)) if v >= 3 else v + 1
        elif kind == 2:
            msg.obs_keys = pick(rng, [["embedding"], ["state", "proprio"], [""], ["STATE"]])
            msg.obs_dims = [LAYOUT.state_dim] + [0] * (len(msg.obs_keys) - 1)
        elif kind == 3:
            msg.obs_dims = [LAYOUT.state_dim + int(rng.choice([-LAYOUT.state_dim, -1, 1, 100]))]
        elif kind == 4:
            msg.obs_dims = pick(rng, [[], [LAYOUT.state_dim, 1]])
        elif kind == 5:
            msg.action_dim = int(rng.choice([0, 1, LAYOUT.action_dim + 1, 2**32 - 1]))
        elif kind == 6:  # no steps or no envs
            msg = self.chunk(v, steps=0) if rng.random() < 0.5 else self.chunk(v, envs=0)
        elif kind in (7, 8, 9):  # a field truncated, extended or with a non-finite value
            name = str(rng.choice(ROLLOUT_FIELDS + EPISODE_FIELDS[:1]))
            values = getattr(msg, name)
            if kind == 7 or (kind == 9 and not len(values)):
                setattr(msg, name, values[: int(rng.integers(0, len(values)))] if len(values) else [1.0])
            elif kind == 8:
                values.extend([0.5] * int(rng.integers(1, 40)))
            else:
                values[int(rng.integers(len(values)))] = float(rng.choice(NON_FINITE))
        elif kind == 10:
            name = str(rng.choice(EPISODE_FIELDS))
            getattr(msg, name).append(1.0)
        elif kind == 11:
            msg.num_steps, msg.num_envs = int(rng.integers(2**16, 2**32)), int(rng.integers(2**16, 2**32))
        elif kind == 12:
            return [(self.rollouts, mutate(serialize_message(msg), rng))]
        elif kind == 13:  # the same chunk twice: both are taken
            return [(self.rollouts, serialize_message(msg))] * 2
        elif kind == 14:  # finite values far from any actor's, within the fields' bound
            name = str(rng.choice(ROLLOUT_FIELDS))
            values = getattr(msg, name)
            values[int(rng.integers(len(values)))] = float(rng.choice([-MAX_MAGNITUDE, MAX_MAGNITUDE, -1e3, 1e3, 90.0]))
        return [(self.rollouts, serialize_message(msg))]


@pytest.mark.timeout(180)
def test_learner_node_counts_every_malformed_rollout_chunk(tmp_path):
    started = time.monotonic()
    process, log = start_node(
        "learner_node",
        tmp_path,
        *params(
            task=TASK,
            obs_kind="oracle",
            total_steps=10**9,
            samples_per_update=4 * HORIZON * NUM_ENVS,
            num_minibatches=1,
            num_epochs=1,
            checkpoint_every=10**6,
            eval_episodes=0,
            diagnostics_period_s=DIAGNOSTICS_PERIOD_S,
        ),
    )
    with Driver("learner") as driver:
        versions: list[int] = []
        driver.node.create_subscription(
            PolicyWeights, POLICY_WEIGHTS, lambda m: versions.append(m.version), WEIGHTS_QOS
        )
        rollouts = driver.topic(
            RolloutChunk,
            ROLLOUTS,
            ROLLOUT_QOS,
            (
                malformed(ROLLOUTS),
                "counters/chunks_accepted",
                "counters/chunks_dropped_lag",
                "counters/chunks_dropped_unknown_version",
            ),
        )
        try:
            driver.wait_ready(process, log)
            assert driver.spin_until(lambda: versions, 10), "no initial weights"
            cases = LearnerCases(np.random.default_rng(SEED), rollouts)

            def follow():
                cases.version = max(versions)

            fuzz(driver, process, log, [rollouts], cases.case, sync=follow)
            figures = dict(driver.figures)
            assert figures[malformed(ROLLOUTS)] >= 0.4 * CASES_PER_TOPIC, figures
            for name in ("chunks_accepted", "chunks_dropped_lag", "chunks_dropped_unknown_version"):
                assert figures[f"counters/{name}"] >= 0.03 * CASES_PER_TOPIC, (name, figures)
            assert max(versions) >= 10, versions

            # Good input afterwards: good chunks are trained on, and a newer version comes out.
            newest = max(versions)
            for _ in range(8):
                driver.send([(rollouts, serialize_message(cases.chunk(newest)))])
            assert driver.spin_until(lambda: max(versions) > newest, 20), "no new version"
        finally:
            stop_node(process, log)
    report("learner", [rollouts], started, figures)
