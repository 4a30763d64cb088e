"""The actor node: a copy of the policy that drives one sim node's envs and sends rollout chunks to the learner.

    python -m nodes.actor_node --ros-args -r __node:=actor -r __ns:=/sim0 -p actor_id:=actor0 -p obs_kind:=oracle

For each EnvStep s of its sim node (and, for pixels, the frame of the same step: same sequence and stamp, an
EmbeddingBatch, or a TokenBatch for a policy that pools the patch tokens itself) it samples actions from the
policy and answers with ActionBatch s (`steps_answered`). Pairing is exact: a frame of another step is never used
(a frame older than the step, or one replaced by another of the same step, is `stale_frames`; a frame of the kind
the policy does not read is malformed; an EnvStep the actor has already answered is `duplicate_steps` and gets
the same actions again, one it holds already is `duplicate_steps` too, one older than a step it answered is
`stale_steps`; a step that does not follow the previous one, e.g. after a sim restart, discards the chunk in
progress: `chunks_discarded`). Steps wait for their frames and are answered in order; one whose frame
never comes (a later frame came first, or more than MAX_PENDING_STEPS wait) is `unanswered_steps`. The gauges
steps_waiting, frames_waiting and weights_waiting count what is held meanwhile: each message received is in one
counter or gauge.
Chunks of `horizon` steps go to /precontrol/rollouts tagged with the policy version and actor id. Weights
(/precontrol/policy_weights) are verified with the run's key before use; rejected ones are logged and counted
(`weights_rejected`) and the actor keeps its version. Verified weights take effect between chunks, so one version
produces a whole chunk (`weights_applied`; newer ones that come first: `weights_superseded`). The actor acts only
once it holds a policy. With deterministic:=true it acts with the policy mean: given the same weights, replaying a
recorded run's images and env steps into a fresh encoder and actor reproduces the recorded ActionBatch messages
exactly (tests/test_replay_graph.py).
"""

import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
from precontrol_interfaces.msg import ActionBatch, EmbeddingBatch, EnvStep, PolicyWeights, RolloutChunk, TokenBatch

from learner.rl.actor_critic import ActorCritic, ActorCriticSpec
from learner.rl.chunk import ChunkAssembler
from learner.rl.config import encoder_output
from msgs_py.rollout import rollout_msg
from msgs_py.steps import EnvStepArrays, action_batch_msg, read_embedding_batch, read_env_step, read_token_batch
from msgs_py.topics import ACTIONS, EMBEDDINGS, ENV_STEP, POLICY_WEIGHTS, ROLLOUTS, TOKENS
from msgs_py.weights import VerifiedWeights, WeightsRejected, verify_weights
from msgs_py.weights_key import load_weights_key
from nodes.base import PrecontrolNode, run_node
from nodes.diagnostics import Diagnostics
from nodes.graph import ROLLOUT_QOS, STEP_QOS, WEIGHTS_QOS
from nodes.parameters import ActorNodeConfig
from sim.env import CONTROL_DT

MAX_PENDING_FRAMES = 8
"""Frames (embeddings or tokens) that arrived before their EnvStep, kept until it comes (lock step: at most one or
two)."""
MAX_PENDING_STEPS = 8
"""EnvSteps waiting for their frame, answered in order. A lock-step sim has one at a time; a replayed
bag does not wait for the actor, so a slow frame lets the next steps arrive before it."""


StepKey = tuple[int, int]
"""(incarnation, sequence): which sim node run and which of its steps."""
Frame = tuple[str, np.ndarray]
"""A step's image as the policy observation key it fills and its value: ("embedding", (N, D)) or ("tokens",
(N, L, D))."""


@dataclass
class PendingWeights:
    """Verified weights waiting to be applied, with the policy shape they are for."""

    weights: VerifiedWeights
    spec: ActorCriticSpec
    published_ns: int
    """When the learner stamped them, for the apply latency."""
    policy: ActorCritic
    """The policy they make, built and checked on arrival."""


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def incarnation(sequence: int, header) -> int:
    """The sim node run a step belongs to: its stamp less sequence x dt (the node's start, to 1 ms)."""
    return round((stamp_ns(header) - sequence * CONTROL_DT * 1e9) / 1e6)


class ActorNode(PrecontrolNode[ActorNodeConfig]):
    def __init__(self):
        super().__init__("actor", ActorNodeConfig)
        c = self.config
        if c.obs_kind not in ("pixels", "oracle"):
            raise ValueError(f"obs_kind must be 'pixels' or 'oracle', got {c.obs_kind!r}")
        torch.set_num_threads(c.torch_threads)
        torch.manual_seed(c.seed)  # action sampling draws from torch's global generator
        self.key = load_weights_key()
        self.diagnostics = Diagnostics(self, c.actor_id)
        self.policy: ActorCritic | None = None
        self.policy_config: dict = {}
        self.version = -1
        self.pending_weights: PendingWeights | None = None
        self.chunks_this_version = 0
        self.chunk: ChunkAssembler | None = None  # sized on the first step the policy acts on
        self.steps: dict[StepKey, EnvStepArrays] = {}  # EnvSteps waiting to be acted on, oldest first
        self.frames: dict[StepKey, Frame] = {}  # frames waiting for their EnvStep
        self.last_key: StepKey | None = None  # the step last acted on
        self.last_actions: ActionBatch | None = None
        self.action_pub = self.create_publisher(ActionBatch, ACTIONS, STEP_QOS)
        self.rollout_pub = self.create_publisher(RolloutChunk, ROLLOUTS, ROLLOUT_QOS)
        self.subscribe(PolicyWeights, POLICY_WEIGHTS, self.on_weights, WEIGHTS_QOS, parse=self.read_weights)
        self.subscribe(EnvStep, ENV_STEP, self.on_env_step, STEP_QOS, parse=self.read_step)
        if c.obs_kind == "pixels":  # the encoder node publishes one of the two (its output parameter)
            self.subscribe(EmbeddingBatch, EMBEDDINGS, self.on_frame, STEP_QOS, parse=self.read_embeddings)
            self.subscribe(TokenBatch, TOKENS, self.on_frame, STEP_QOS, parse=self.read_tokens)
        self.create_timer(c.diagnostics_period_s, self.publish_diagnostics)
        self.get_logger().info(f"{c.actor_id}: {c.obs_kind}, horizon {c.horizon}; waiting for policy weights")

    # --- weights -----------------------------------------------------------------------------------------
    def read_weights(self, msg: PolicyWeights) -> PendingWeights | None:
        """Verified weights as a ready policy, or None (logged, counted as weights_rejected) for weights that must
        not be used: a bad signature, a version not newer than the one held, another obs_kind, a config that
        does not describe a policy, tensors that do not fit it, or non-finite values."""
        received = time.time_ns()
        newest = max(self.version, self.pending_weights.weights.version if self.pending_weights else -1)
        try:
            weights = verify_weights(msg, self.key, newer_than=newest)
            try:
                fields = weights.config["actor_critic"]
                spec = ActorCriticSpec(**{**fields, "hidden_sizes": tuple(fields["hidden_sizes"])})
                policy = ActorCritic(spec).eval()
                policy.load_state_dict(weights.state_dict)  # strict: a missing or extra tensor raises
            except (KeyError, TypeError, ValueError, RuntimeError) as error:
                raise WeightsRejected(f"weights version {weights.version} do not make a policy: {error}") from None
            if spec.obs_kind != self.config.obs_kind:
                raise WeightsRejected(f"weights version {weights.version} are for obs_kind {spec.obs_kind!r}")
            if not all(torch.isfinite(tensor).all() for tensor in policy.state_dict().values()):
                raise WeightsRejected(f"weights version {weights.version} hold non-finite values")
        except WeightsRejected as rejected:
            self.diagnostics.count("weights_rejected")
            self.get_logger().error(
                f"rejected policy weights, keeping version {self.version}: {rejected}", throttle_duration_sec=1.0
            )
            return None
        self.diagnostics.sample("weights_receive_latency_s", (received - stamp_ns(msg.header)) / 1e9)
        return PendingWeights(weights, spec, stamp_ns(msg.header), policy)

    def on_weights(self, pending: PendingWeights | None) -> None:
        if pending is None:
            return
        if self.pending_weights is not None:
            self.diagnostics.count("weights_superseded")  # never used: newer ones came before a chunk boundary
        self.pending_weights = pending
        if self.policy is None or self.chunk is None or self.chunk.empty:
            self.apply_weights()
            self.try_act()

    def apply_weights(self) -> None:
        pending, self.pending_weights = self.pending_weights, None
        assert pending is not None  # called only with weights pending
        weights = pending.weights
        first = self.policy is None
        if self.policy is None or self.policy.spec != pending.spec:
            self.chunk = None
        self.policy = pending.policy
        self.policy_config, self.version = weights.config, weights.version
        self.chunks_this_version = 0
        self.diagnostics.count("weights_applied")
        if first:
            self.get_logger().info(f"{self.config.actor_id}: policy version {self.version} received; acting")
        self.diagnostics.set("policy_version", self.version)
        self.diagnostics.sample("weights_apply_latency_s", (time.time_ns() - pending.published_ns) / 1e9)

    # --- steps -------------------------------------------------------------------------------------------
    def expected_shapes(self) -> dict[str, tuple[int, ...]]:
        """The per-sample observation shapes the policy held takes ({} before the first weights)."""
        return self.policy.spec.obs_shapes if self.policy else {}

    def read_step(self, msg: EnvStep) -> tuple[StepKey, EnvStepArrays]:
        """-> (its key, its arrays); ValueError for sizes that do not fit, non-finite values, or proprio / state
        widths other than the policy's."""
        shapes = self.expected_shapes()
        proprio, state = shapes.get("proprio"), shapes.get("state")
        arrays = read_env_step(msg, proprio_dim=proprio[0] if proprio else None, state_dim=state[0] if state else None)
        return (incarnation(msg.sequence, msg.header), msg.sequence), arrays

    def on_env_step(self, step: tuple[StepKey, EnvStepArrays]) -> None:
        key, arrays = step
        if key == self.last_key:
            # The sim sent the step again (it timed out waiting): answer with the same actions, act not twice.
            self.diagnostics.count("duplicate_steps")
            self.action_pub.publish(self.last_actions)
            return
        if key in self.steps:
            self.diagnostics.count("duplicate_steps")  # re-sent before the actor could act on it: it waits already
            return
        if self.last_key is not None and key[0] == self.last_key[0] and key[1] < self.last_key[1]:
            # Older than a step already acted on: its sim has moved on, and acting would break the chunk.
            self.diagnostics.count("stale_steps")
            return
        for old in [k for k in self.steps if k[0] != key[0]]:  # the sim restarted: nobody waits for these
            self.drop_step(old)
        self.steps[key] = arrays
        while len(self.steps) > MAX_PENDING_STEPS:
            self.drop_step(next(iter(self.steps)))
        self.try_act()

    def drop_step(self, key: StepKey) -> None:
        del self.steps[key]
        self.diagnostics.count("unanswered_steps")

    def check_frame(self, msg: EmbeddingBatch | TokenBatch, kind: str) -> None:
        """ValueError for a frame from another encoder than the policy's, or of the kind the policy does not read
        (tokens for a policy that reads the pooled embedding, or the other way round)."""
        encoder = self.policy_config.get("encoder")
        if encoder and msg.encoder != encoder:
            self.diagnostics.count("encoder_mismatches")
            raise ValueError(f"{kind} from encoder {msg.encoder!r}, the policy was trained on {encoder!r}")
        if self.policy is not None and kind not in self.policy.spec.obs_shapes:
            pooling = self.policy.spec.pooling
            raise ValueError(
                f"{kind} frames, but policy version {self.version} (pooling {pooling!r}) does not read {kind}: the "
                f"encoder node must run with output:={encoder_output(pooling)}"
            )

    def read_embeddings(self, msg: EmbeddingBatch) -> tuple[StepKey, Frame]:
        """-> (the key of their step, ("embedding", (N, D))); ValueError for another encoder or frame kind than the
        policy's, sizes that do not fit, non-finite values, or a width other than the policy's."""
        self.check_frame(msg, "embedding")
        shape = self.expected_shapes().get("embedding")
        embeddings = np.array(read_embedding_batch(msg, dim=shape[0] if shape else None))
        return (incarnation(msg.sequence, msg.header), msg.sequence), ("embedding", embeddings)

    def read_tokens(self, msg: TokenBatch) -> tuple[StepKey, Frame]:
        """-> (the key of their step, ("tokens", (N, L, D))); ValueError as read_embeddings, and for a token count
        or width other than the policy's."""
        self.check_frame(msg, "tokens")
        num_tokens, dim = self.expected_shapes().get("tokens", (None, None))
        tokens = read_token_batch(msg, num_tokens=num_tokens, dim=dim)
        return (incarnation(msg.sequence, msg.header), msg.sequence), ("tokens", tokens)

    def on_frame(self, received: tuple[StepKey, Frame]) -> None:
        key, frame = received
        if self.last_key is not None and key[0] == self.last_key[0] and key[1] <= self.last_key[1]:
            self.diagnostics.count("stale_frames")  # a frame of a step already acted on
            return
        if key in self.frames:
            self.diagnostics.count("stale_frames")  # the frame of this step that came first gives way
        self.frames[key] = frame
        while len(self.frames) > MAX_PENDING_FRAMES:
            self.frames.pop(next(iter(self.frames)))
            self.diagnostics.count("stale_frames")
        self.try_act()

    def observation(self, key: StepKey) -> dict[str, np.ndarray] | None:
        """The policy observation of the waiting step `key`, or None while its frame has not arrived."""
        arrays = self.steps[key]
        if self.config.obs_kind == "oracle":
            if arrays.state.shape[1] == 0:
                raise ValueError("EnvStep carries no oracle state (start the sim node with send_state:=true)")
            return {"state": arrays.state}
        frame = self.frames.get(key)
        if frame is None:
            return None
        kind, image = frame
        if self.policy is not None and kind not in self.policy.spec.obs_shapes:  # it arrived before the weights
            raise ValueError(f"a {kind} frame for step {key[1]}, policy version {self.version} does not read {kind}")
        if image.shape[0] != arrays.num_envs:
            raise ValueError(f"{kind} for {image.shape[0]} envs, EnvStep has {arrays.num_envs}")
        if self.policy is not None and "state" in self.policy.spec.obs_shapes:  # an asymmetric critic's input
            if arrays.state.shape[1] == 0:
                raise ValueError("EnvStep carries no oracle state for the asymmetric critic (send_state:=true)")
            return {kind: image, "proprio": arrays.proprio, "state": arrays.state}
        return {kind: image, "proprio": arrays.proprio}

    def try_act(self) -> None:
        """Act on the waiting steps, oldest first, as far as their frames have arrived."""
        while self.steps and self.policy is not None:
            key = next(iter(self.steps))
            try:
                obs = self.observation(key)
            except ValueError as error:  # the step and its frame do not go together: bad input, not a failure
                self.count_malformed(self.resolve_topic_name(ENV_STEP), error)
                del self.steps[key]  # counted once, as malformed
                continue
            if obs is None:
                if not any(k in self.frames for k in self.steps if k != key):
                    return
                self.drop_step(key)  # a later step's frame came first (frames come in order): its own was lost
            elif not self.act(key, obs):
                return

    def act(self, key: StepKey, obs: dict[str, np.ndarray]) -> bool:
        """Answer step `key` with actions and book it into the chunk; False if it must wait for newer weights."""
        arrays = self.steps[key]
        chunk = self.record_outcome(key, arrays, obs)  # books a step once, however often try_act sees it
        if chunk.empty and self.pending_weights is not None:
            self.apply_weights()
            chunk = self.sized_chunk(arrays.num_envs)  # weights of another shape need a chunk of theirs
        policy = self.policy
        assert policy is not None  # try_act acts only with a policy
        if chunk.empty and 0 < self.config.chunks_per_version <= self.chunks_this_version:
            return False  # synchronous mode: the step waits for the policy the learner makes from this chunk
        del self.steps[key]
        for old in [k for k in self.frames if k[0] != key[0] or k[1] <= key[1]]:
            if old != key:
                self.diagnostics.count("stale_frames")
            del self.frames[old]
        tensors = {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in obs.items()}
        with torch.no_grad():
            actions, log_probs, values = policy.act(tensors, self.config.deterministic)
        if not torch.isfinite(actions).all():  # finite inputs and weights: the policy itself is broken
            raise FloatingPointError(f"policy version {self.version} made non-finite actions for step {key[1]}")
        msg = action_batch_msg(key[1], self.version, actions.clamp(-1.0, 1.0).numpy())
        msg.header.stamp = self.get_clock().now().to_msg()
        self.action_pub.publish(msg)
        self.diagnostics.count("steps_answered")
        self.last_key, self.last_actions = key, msg
        chunk.add_action(key[1], self.version, obs, actions.numpy(), log_probs.numpy(), values.numpy())
        return True

    def sized_chunk(self, num_envs: int) -> ChunkAssembler:
        """The chunk in progress, or a new one on the first step, after a new policy shape or sim size."""
        assert self.policy is not None  # a chunk holds what the policy acting sees and does
        if self.chunk is None or self.chunk.num_envs != num_envs:
            self.chunk = ChunkAssembler(
                self.config.horizon, num_envs, self.policy.spec.obs_shapes, self.policy.spec.action_dim
            )
        return self.chunk

    def record_outcome(self, key: StepKey, arrays: EnvStepArrays, obs: dict[str, np.ndarray]) -> ChunkAssembler:
        """Book the step that just arrived as the outcome of the previous action and send the chunk once full.
        -> the chunk the step's action goes into."""
        policy = self.policy
        assert policy is not None  # steps are booked only while a policy acts
        chunk = self.sized_chunk(arrays.num_envs)
        if not chunk.awaiting_outcome:
            return chunk
        last = self.last_key
        if last is None or key != (last[0], last[1] + 1):
            self.diagnostics.count("chunks_discarded")
            self.get_logger().warning(
                f"step {key[1]} does not follow step {last[1] if last else None} (sim restarted?): "
                f"discarding the chunk in progress"
            )
            chunk.reset()
            return chunk
        chunk.add_outcome(
            arrays.reward,
            arrays.done,
            arrays.timeout,
            arrays.episode_return,
            arrays.episode_length,
            arrays.episode_success,
        )
        if chunk.full:
            with torch.no_grad():
                last_values = policy.value(
                    {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in obs.items()}
                ).numpy()
            rollout = chunk.rollout(self.config.actor_id, obs, last_values)
            msg = rollout_msg(rollout)
            msg.header.stamp = self.get_clock().now().to_msg()
            self.rollout_pub.publish(msg)
            self.diagnostics.count("chunks_sent")
            self.chunks_this_version += 1
            self.diagnostics.count("env_steps", chunk.horizon * chunk.num_envs)
            chunk.reset()
        return chunk

    def publish_diagnostics(self) -> None:
        self.set_waiting()
        self.diagnostics.publish(version=self.version)

    def set_waiting(self) -> None:
        """Gauges of the messages held for later, so that the counters and these account for every message."""
        self.diagnostics.set("steps_waiting", len(self.steps))
        self.diagnostics.set("frames_waiting", len(self.frames))
        self.diagnostics.set("weights_waiting", self.pending_weights is not None)

    def destroy_node(self):
        self.set_waiting()
        self.diagnostics.write(version=self.version)
        super().destroy_node()


def main() -> int:
    return run_node(ActorNode)


if __name__ == "__main__":
    sys.exit(main())
