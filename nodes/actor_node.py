"""The actor node: a copy of the policy that drives one sim node's envs and sends rollout chunks to the learner.

    python -m nodes.actor_node --ros-args -r __node:=actor -r __ns:=/sim0 -p actor_id:=actor0 -p obs_kind:=oracle

For each EnvStep s of its sim node (and, for pixels, the EmbeddingBatch of the same step: same sequence and
stamp) it samples actions from the policy and answers with ActionBatch s. Pairing is exact: a frame of
another step is never used (an embedding older than the step is `stale_frames`, an EnvStep the actor has
already answered is `duplicate_steps` and gets the same actions again, a step that does not follow the
previous one, e.g. after a sim restart, discards the chunk in progress: `chunks_discarded`). Steps wait for
their embeddings and are answered in order; one whose frame never comes (a later frame came first, or more
than MAX_PENDING_STEPS wait) is `unanswered_steps`.
Chunks of `horizon` steps go to /precontrol/rollouts tagged with the policy version and actor id. Weights
(/precontrol/policy_weights) are verified with the run's key before use; rejected ones are logged and
counted (`weights_rejected`) and the actor keeps its version. Verified weights take effect between chunks,
so one version produces a whole chunk. The actor acts only once it holds a policy. With deterministic:=true
it acts with the policy mean: given the same weights, replaying a recorded run's images and env steps into a
fresh encoder and actor reproduces the recorded ActionBatch messages exactly (tests/test_replay_graph.py).
"""
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

from learner.actor_critic import ActorCritic, ActorCriticSpec
from msgs_py.rollout import rollout_msg
from msgs_py.steps import action_batch_msg, read_embedding_batch, read_env_step
from msgs_py.weights import WeightsRejected, verify_weights
from msgs_py.weights_key import load_weights_key
from nodes.base import PrecontrolNode, run_node
from nodes.chunk import ChunkAssembler
from nodes.diagnostics import Diagnostics
from nodes.graph import (ACTIONS, EMBEDDINGS, ENV_STEP, POLICY_WEIGHTS, ROLLOUT_QOS, ROLLOUTS, STEP_QOS,
                         WEIGHTS_QOS)
from precontrol_interfaces.msg import ActionBatch, EmbeddingBatch, EnvStep, PolicyWeights, RolloutChunk
from sim.env import CONTROL_DT

MAX_PENDING_EMBEDDINGS = 8
"""Embeddings that arrived before their EnvStep, kept until it comes (lock step: at most one or two)."""
MAX_PENDING_STEPS = 8
"""EnvSteps waiting for their embedding, answered in order. A lock-step sim has one at a time; a replayed
bag does not wait for the actor, so a slow frame lets the next steps arrive before it."""


@dataclass
class ActorNodeConfig:
    actor_id: str = "actor0"
    """name in the chunks it sends (the learner measures lag per actor)"""
    obs_kind: str = "pixels"
    """"pixels" (embedding + proprio) or "oracle" (EnvStep state)"""
    horizon: int = 32
    """steps per rollout chunk (MVP: 32)"""
    chunks_per_version: int = 0
    """chunks sent under one policy version before the actor waits for a newer one. 1, with the learner's
    samples_per_update = actors x envs x horizon, is synchronous PPO as MVP runs it (policy lag 0); 0 = never
    wait (asynchronous: the sims never idle during updates, chunks lag 1-2 versions)"""
    seed: int = 0
    """seed of action sampling"""
    deterministic: bool = False
    """act with the policy mean instead of sampling (evaluation runs, and runs whose replay must reproduce
    the recorded actions bit for bit); chunks still go to the learner"""
    torch_threads: int = 1
    """torch threads for the policy (a small MLP: one is plenty)"""
    diagnostics_period_s: float = 5.0
    """how often counters and latencies are published and written"""


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def incarnation(sequence: int, header) -> int:
    """The sim node run a step belongs to: its stamp less sequence x dt (the node's start, to 1 ms)."""
    return round((stamp_ns(header) - sequence * CONTROL_DT * 1e9) / 1e6)


class ActorNode(PrecontrolNode):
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
        self.pending_weights = None
        self.chunks_this_version = 0
        self.chunk: ChunkAssembler | None = None   # sized on the first step the policy acts on
        self.steps = {}                 # key -> EnvStep arrays waiting to be acted on, oldest first
        self.embeddings = {}            # key -> (N, D) embeddings waiting for their EnvStep
        self.last_key = None            # (incarnation, sequence) of the step last acted on
        self.last_actions: ActionBatch | None = None
        self.action_pub = self.create_publisher(ActionBatch, ACTIONS, STEP_QOS)
        self.rollout_pub = self.create_publisher(RolloutChunk, ROLLOUTS, ROLLOUT_QOS)
        self.subscribe(PolicyWeights, POLICY_WEIGHTS, self.on_weights, WEIGHTS_QOS)
        self.subscribe(EnvStep, ENV_STEP, self.on_env_step, STEP_QOS)
        if c.obs_kind == "pixels":
            self.subscribe(EmbeddingBatch, EMBEDDINGS, self.on_embeddings, STEP_QOS)
        self.create_timer(c.diagnostics_period_s, self.publish_diagnostics)
        self.get_logger().info(f"{c.actor_id}: {c.obs_kind}, horizon {c.horizon}; waiting for policy weights")

    # --- weights -----------------------------------------------------------------------------------------
    def on_weights(self, msg: PolicyWeights) -> None:
        received = time.time_ns()
        newest = max(self.version, self.pending_weights.version if self.pending_weights else -1)
        try:
            weights = verify_weights(msg, self.key, newer_than=newest)
            spec = weights.config["actor_critic"]
            spec = ActorCriticSpec(**{**spec, "hidden_sizes": tuple(spec["hidden_sizes"])})
            if spec.obs_kind != self.config.obs_kind:
                raise WeightsRejected(f"weights version {weights.version} are for obs_kind {spec.obs_kind!r}")
        except WeightsRejected as rejected:
            self.diagnostics.count("weights_rejected")
            self.get_logger().error(f"rejected policy weights, keeping version {self.version}: {rejected}",
                                    throttle_duration_sec=1.0)
            return
        self.diagnostics.sample("weights_receive_latency_s", (received - stamp_ns(msg.header)) / 1e9)
        weights.spec, weights.published_ns = spec, stamp_ns(msg.header)
        self.pending_weights = weights
        if self.policy is None or self.chunk is None or self.chunk.empty:
            self.apply_weights()
            self.try_act()

    def apply_weights(self) -> None:
        weights, self.pending_weights = self.pending_weights, None
        first = self.policy is None
        if first or self.policy.spec != weights.spec:
            self.policy = ActorCritic(weights.spec).eval()
            self.chunk = None
        self.policy.load_state_dict(weights.state_dict)  # strict: a missing or extra tensor raises
        self.policy_config, self.version = weights.config, weights.version
        self.chunks_this_version = 0
        self.diagnostics.count("weights_applied")
        if first:
            self.get_logger().info(f"{self.config.actor_id}: policy version {self.version} received; acting")
        self.diagnostics.set("policy_version", self.version)
        self.diagnostics.sample("weights_apply_latency_s", (time.time_ns() - weights.published_ns) / 1e9)

    # --- steps -------------------------------------------------------------------------------------------
    def on_env_step(self, msg: EnvStep) -> None:
        key = (incarnation(msg.sequence, msg.header), msg.sequence)
        if key == self.last_key:
            # The sim sent the step again (it timed out waiting): answer with the same actions, act not twice.
            self.diagnostics.count("duplicate_steps")
            self.action_pub.publish(self.last_actions)
            return
        if key in self.steps:
            return  # re-sent before the actor could act on it: it is waiting already
        for old in [k for k in self.steps if k[0] != key[0]]:  # the sim restarted: nobody waits for these
            self.drop_step(old)
        self.steps[key] = read_env_step(msg)
        while len(self.steps) > MAX_PENDING_STEPS:
            self.drop_step(next(iter(self.steps)))
        self.try_act()

    def drop_step(self, key) -> None:
        del self.steps[key]
        self.diagnostics.count("unanswered_steps")

    def on_embeddings(self, msg: EmbeddingBatch) -> None:
        key = (incarnation(msg.sequence, msg.header), msg.sequence)
        encoder = self.policy_config.get("encoder")
        if encoder and msg.encoder != encoder:
            self.diagnostics.count("encoder_mismatches")
            raise ValueError(f"embeddings from encoder {msg.encoder!r}, the policy was trained on {encoder!r}")
        if self.last_key is not None and key[0] == self.last_key[0] and key[1] <= self.last_key[1]:
            self.diagnostics.count("stale_frames")  # a frame of a step already acted on
            return
        self.embeddings[key] = np.array(read_embedding_batch(msg))
        while len(self.embeddings) > MAX_PENDING_EMBEDDINGS:
            self.embeddings.pop(next(iter(self.embeddings)))
            self.diagnostics.count("stale_frames")
        self.try_act()

    def observation(self, key) -> dict[str, np.ndarray] | None:
        """The policy observation of the waiting step `key`, or None while its embedding has not arrived."""
        arrays = self.steps[key]
        if self.config.obs_kind == "oracle":
            if arrays.state.shape[1] == 0:
                raise ValueError("EnvStep carries no oracle state (start the sim node with send_state:=true)")
            return {"state": arrays.state}
        embedding = self.embeddings.get(key)
        if embedding is None:
            return None
        if embedding.shape[0] != arrays.num_envs:
            raise ValueError(f"embeddings for {embedding.shape[0]} envs, EnvStep has {arrays.num_envs}")
        return {"embedding": embedding, "proprio": arrays.proprio}

    def try_act(self) -> None:
        """Act on the waiting steps, oldest first, as far as their embeddings have arrived."""
        while self.steps and self.policy is not None:
            key = next(iter(self.steps))
            try:
                obs = self.observation(key)
            except ValueError:  # logged and counted as malformed by the node's callback wrapper
                self.drop_step(key)
                raise
            if obs is None:
                if not any(k in self.embeddings for k in self.steps if k != key):
                    return
                self.drop_step(key)  # a later step's frame came first (frames come in order): its own was lost
            elif not self.act(key, obs):
                return

    def act(self, key, obs: dict[str, np.ndarray]) -> bool:
        """Answer step `key` with actions and book it into the chunk; False if it must wait for newer weights."""
        arrays = self.steps[key]
        self.record_outcome(key, arrays, obs)  # books a step once, however often try_act sees it
        if self.chunk.empty and self.pending_weights is not None:
            self.apply_weights()
        if self.chunk.empty and 0 < self.config.chunks_per_version <= self.chunks_this_version:
            return False  # synchronous mode: the step waits for the policy the learner makes from this chunk
        del self.steps[key]
        for old in [k for k in self.embeddings if k[0] != key[0] or k[1] <= key[1]]:
            if old != key:
                self.diagnostics.count("stale_frames")
            del self.embeddings[old]
        tensors = {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in obs.items()}
        with torch.no_grad():
            actions, log_probs, values = self.policy.act(tensors, self.config.deterministic)
        msg = action_batch_msg(key[1], self.version, actions.clamp(-1.0, 1.0).numpy())
        msg.header.stamp = self.get_clock().now().to_msg()
        self.action_pub.publish(msg)
        self.last_key, self.last_actions = key, msg
        self.chunk.add_action(key[1], self.version, obs, actions.numpy(), log_probs.numpy(), values.numpy())
        return True

    def record_outcome(self, key, arrays, obs) -> None:
        """Book the step that just arrived as the outcome of the previous action; send the chunk once full."""
        chunk = self.chunk
        if chunk is None or chunk.num_envs != arrays.num_envs:  # first step, a new policy shape or sim size
            obs_dims = {key: shape[0] for key, shape in self.policy.spec.obs_shapes.items()}
            self.chunk = chunk = ChunkAssembler(self.config.horizon, arrays.num_envs, obs_dims,
                                                self.policy.spec.action_dim)
        if not chunk.awaiting_outcome:
            return
        if self.last_key is None or key != (self.last_key[0], self.last_key[1] + 1):
            self.diagnostics.count("chunks_discarded")
            self.get_logger().warning(f"step {key[1]} does not follow step {self.last_key[1]} (sim restarted?): "
                                      f"discarding the chunk in progress")
            chunk.reset()
            return
        chunk.add_outcome(arrays.reward, arrays.done, arrays.timeout, arrays.episode_return,
                          arrays.episode_length, arrays.episode_success)
        if chunk.full:
            with torch.no_grad():
                last_values = self.policy.value(
                    {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in obs.items()}).numpy()
            rollout = chunk.rollout(self.config.actor_id, obs, last_values)
            msg = rollout_msg(rollout)
            msg.header.stamp = self.get_clock().now().to_msg()
            self.rollout_pub.publish(msg)
            self.diagnostics.count("chunks_sent")
            self.chunks_this_version += 1
            self.diagnostics.count("env_steps", chunk.horizon * chunk.num_envs)
            chunk.reset()

    def publish_diagnostics(self) -> None:
        self.diagnostics.publish(version=self.version)

    def destroy_node(self):
        self.diagnostics.write(version=self.version)
        super().destroy_node()


def main() -> int:
    return run_node(ActorNode)


if __name__ == "__main__":
    sys.exit(main())
