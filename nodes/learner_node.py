"""The learner node: PPO (learner.rl.ppo, unchanged) on rollout chunks from all actors, weights out to them.

    python -m nodes.learner_node --ros-args -r __node:=learner -p task:=FrankaReach -p obs_kind:=oracle \
        -p total_steps:=200000 -p samples_per_update:=4096

- Publishes the initial policy as version 0, then version k after its k-th update, on
  /precontrol/policy_weights (reliable, transient_local: a late or restarted actor gets the newest), signed
  with the run's key (msgs_py/weights.py). Each version is recorded in <run>/checkpoints/published_version.json
  before it goes out, and a restarted learner publishes after it, checkpoint or not. Weights with a
  non-finite value are never published: that is an internal failure.
- A chunk is read against the policy's shapes and must be finite and within bounds (msgs_py.rollout.read_rollout);
  one that is not is logged and counted as malformed. Each chunk's lag is the learner's version minus the chunk's
  policy version; chunks past max_policy_lag (or from a version it never published) are dropped and counted.
  Once samples_per_update accepted samples wait, they go as one batch to the update thread, which runs the PPO
  update (and everything below) while the executor goes on receiving. An update that makes a weight non-finite
  is undone and its batch dropped (`updates_undone`): its chunks were bad input that no check on one value can
  see. A failure there (an update, a checkpoint or metrics write, the evaluation) is an internal failure: logged
  with its traceback, exit 1, so that the supervisor restarts the learner from its newest checkpoint.
- Counters and gauges every diagnostics_period_s and at every update (nodes.diagnostics).
- Per update: a metrics row in <run>/metrics/metrics.jsonl and .csv and as TensorBoard scalars in
  <run>/metrics/tensorboard (learner.metrics, the trainer's format), TrainingMetrics on /precontrol/metrics, a
  progress line; checkpoints in <run>/checkpoints.
- After num_iterations = total_steps // samples_per_update updates (or total_steps consumed samples): final
  checkpoint, learning_curve.png, a deterministic evaluation in this process (the trainer's evaluate, fresh
  envs) into <run>/eval.md / eval.json, then exit 0.
- resume "auto" continues from the newest checkpoint of the run directory (a restarted learner carries
  on).
The PPO fields (learner.rl.ppo.PPOConfig) are ROS parameters too (its seed also seeds the initial policy and the
evaluation envs); num_iterations is derived from the budget.
"""

import copy
import dataclasses
import json
import os
import queue
import sys
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, fields
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch
from precontrol_interfaces.msg import PolicyWeights, RolloutChunk, TrainingMetrics

from learner.metrics import MetricsLog, plot_learning_curve, progress_line, read_metrics
from learner.rl.actor_critic import ActorCritic, ActorCriticSpec, pixels_spec
from learner.rl.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from learner.rl.chunk import Rollout
from learner.rl.config import PPOConfig
from learner.rl.envs import EVAL_SEED_OFFSET, EpisodeWindow, make_sim_env
from learner.rl.evaluate import final_evaluation
from learner.rl.observation import PolicyObservation, deterministic_policy
from learner.rl.ppo import PPO
from learner.rl.rollout import Batch, make_batch
from msgs_py.metrics import metrics_msg
from msgs_py.rollout import read_rollout
from msgs_py.topics import METRICS, POLICY_WEIGHTS, ROLLOUTS
from msgs_py.weights import pack_weights
from msgs_py.weights_key import load_weights_key
from nodes.base import CLEAN_UP_DEADLINE_S, PrecontrolNode, declare_config, run_node
from nodes.diagnostics import Diagnostics
from nodes.graph import METRICS_QOS, ROLLOUT_QOS, WEIGHTS_QOS
from nodes.parameters import LearnerNodeConfig
from sim import EnvConfig
from sim.vec_env import EnvLayout


@dataclass
class LearnerProgress:
    """What the learner has done so far; checkpoints save it and a resumed learner continues from it."""

    global_step: int = 0
    """Env steps trained on."""
    version: int = 0
    """Version of the policy weights last published."""
    updates: int = 0
    """PPO updates done."""
    train_seconds: float = 0.0
    """Time from the first rollout chunk on, summed over the runs of a resumed learner."""


def read_published_version(path: Path) -> int | None:
    """The last policy version a learner of the run published (write_published_version), or None."""
    try:
        return int(json.loads(path.read_text())["version"])
    except FileNotFoundError:
        return None


def write_published_version(path: Path, version: int) -> None:
    """Record `version` before it is published, atomically (a kill leaves the old or the new file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"version": version}) + "\n")
    tmp.replace(path)


def non_finite_tensors(state_dict: dict[str, torch.Tensor]) -> list[str]:
    return [name for name, tensor in state_dict.items() if not torch.isfinite(tensor).all()]


@dataclass
class PPOSnapshot:
    """What an update changes in a PPO: the policy, Adam's state and the schedule position."""

    policy: dict[str, torch.Tensor]
    optimizer: dict
    iteration: int

    @classmethod
    def of(cls, ppo: PPO) -> "PPOSnapshot":
        policy = {name: tensor.clone() for name, tensor in ppo.actor_critic.state_dict().items()}
        return cls(policy, copy.deepcopy(ppo.optimizer.state_dict()), ppo.iteration)

    def restore(self, ppo: PPO) -> None:
        ppo.actor_critic.load_state_dict(self.policy)
        ppo.optimizer.load_state_dict(self.optimizer)
        ppo.iteration = self.iteration


class LearnerNode(PrecontrolNode[LearnerNodeConfig]):
    def __init__(self):
        super().__init__("learner", LearnerNodeConfig)
        c = self.config
        self.ppo_config = declare_config(self, PPOConfig)
        torch.set_num_threads(c.torch_threads)
        self.key = load_weights_key()
        self.run_dir = Path(
            c.run_dir
            or os.environ.get("PRECONTROL_RUN_DIR")
            or Path("runs") / f"{datetime.now(UTC):%Y%m%d-%H%M%S}-learner"
        )
        (self.run_dir / "metrics").mkdir(parents=True, exist_ok=True)
        self.encoder = None
        if c.obs_kind == "pixels":
            from learner.vision.encoder import load_encoder  # only the pixel path needs the ViT

            self.encoder = load_encoder(c.encoder)
        self.num_iterations = max(1, c.total_steps // c.samples_per_update)
        self.state = LearnerProgress()
        resume = latest_checkpoint(self.run_dir) if c.resume == "auto" else (Path(c.resume) if c.resume else None)
        if resume is not None:
            self.ppo, saved = load_checkpoint(resume)
            self.state = LearnerProgress(**{f.name: saved[f.name] for f in fields(LearnerProgress) if f.name in saved})
            # Versions published after that checkpoint are lost with the old process; skip past them.
            self.state.version += c.checkpoint_every
            self.get_logger().info(f"resumed from {resume}: {self.state}")
        else:
            torch.manual_seed(self.ppo_config.seed)
            self.ppo = PPO(
                ActorCritic(self.policy_spec()),
                dataclasses.replace(self.ppo_config, num_iterations=self.num_iterations),
            )
            if self.encoder is not None:
                self.ppo.actor_critic.load_final_norm(self.encoder.final_norm_state())
        # Actors take only versions newer than theirs: a learner that restarts (with or without a checkpoint)
        # goes on after the last version any learner of this run published.
        self.version_file = self.run_dir / "checkpoints" / "published_version.json"
        published = read_published_version(self.version_file)
        if published is not None:
            self.state.version = max(self.state.version, published + 1)
        self.log = MetricsLog(self.run_dir / "metrics", start_step=self.state.global_step)
        (self.run_dir / "metrics" / "learner_config.json").write_text(
            json.dumps({"learner": asdict(c), "ppo": asdict(self.ppo.config)}, indent=2) + "\n"
        )
        self.diagnostics = Diagnostics(self, "learner")
        self.lags: Counter[int] = Counter()
        self.lock = threading.Lock()
        """Guards what the subscription callback and the update thread share: the accepted chunks, the episode
        window, the lag counts and `updating`."""
        self.batches: list[Batch] = []
        self.batch_lags: list[int] = []
        self.episodes = EpisodeWindow()
        self.last_update: float | None = None
        self.updating = False
        # A learner resumed from the final checkpoint (killed during the final evaluation) has only that left.
        self.done = self.budget_trained()
        self.weights_pub = self.create_publisher(PolicyWeights, POLICY_WEIGHTS, WEIGHTS_QOS)
        self.metrics_pub = self.create_publisher(TrainingMetrics, METRICS, METRICS_QOS)
        self.publish_weights()
        self.updates: queue.SimpleQueue[tuple[list[Batch], list[int]] | None] = queue.SimpleQueue()
        self.update_thread = threading.Thread(target=self.run_updates, name="ppo-updates", daemon=True)
        self.update_thread.start()
        self.subscribe(RolloutChunk, ROLLOUTS, self.on_rollout, ROLLOUT_QOS, parse=self.read_chunk)
        # Between updates too: chunks that are dropped or malformed never lead to one.
        self.create_timer(c.diagnostics_period_s, self.publish_diagnostics)
        self.get_logger().info(
            f"{c.task} {c.obs_kind}: {self.num_iterations} updates of {c.samples_per_update} "
            f"samples, run directory {self.run_dir}"
        )

    def policy_spec(self) -> ActorCriticSpec:
        c = self.config
        layout = EnvLayout.of(EnvConfig(task=c.task, image_size=0))
        if c.obs_kind == "oracle":
            return ActorCriticSpec("oracle", layout.action_dim, state_dim=layout.state_dim, init_std=c.init_std)
        assert self.encoder is not None  # loaded for the pixel observations
        return pixels_spec(
            layout.action_dim,
            layout.proprio_dim,
            self.encoder,
            c.pooling,
            init_std=c.init_std,
            critic_state_dim=layout.state_dim if c.asymmetric_critic else 0,
            state_decoder=c.predict_state,
        )

    def publish_weights(self) -> None:
        spec = self.ppo.actor_critic.spec
        config = {
            "actor_critic": asdict(spec),
            "task": self.config.task,
            "encoder": self.config.encoder if spec.obs_kind == "pixels" else "",
        }
        state_dict = self.ppo.actor_critic.state_dict()
        broken = non_finite_tensors(state_dict)
        if broken:  # an internal failure: the update diverged; the restarted learner resumes from a checkpoint
            raise FloatingPointError(f"policy version {self.state.version} has non-finite {broken}: not published")
        write_published_version(self.version_file, self.state.version)
        msg = pack_weights(state_dict, self.state.version, self.key, config)
        msg.header.stamp = self.get_clock().now().to_msg()
        self.weights_pub.publish(msg)

    def read_chunk(self, msg: RolloutChunk) -> Rollout:
        """A chunk the policy can train on; ValueError for sizes that do not fit, non-finite values, or
        observations and actions of another shape than the policy's."""
        self.diagnostics.count("chunks_received")
        spec = self.ppo.actor_critic.spec
        return read_rollout(msg, obs_shapes=spec.obs_shapes, action_dim=spec.action_dim)

    def on_rollout(self, rollout: Rollout) -> None:
        if self.done:
            return
        if self.last_update is None:  # the clock starts with the first data, not with the process
            self.last_update = time.monotonic()
        lag = self.state.version - rollout.policy_version
        if lag < 0 or lag > self.config.max_policy_lag:
            self.diagnostics.count("chunks_dropped_lag" if lag > 0 else "chunks_dropped_unknown_version")
            self.get_logger().warning(
                f"dropped a chunk of {rollout.actor_id} at version {rollout.policy_version} "
                f"(learner at {self.state.version})",
                throttle_duration_sec=5.0,
            )
            return
        t = torch.as_tensor
        batch = make_batch(
            {k: t(v) for k, v in rollout.obs.items()},
            t(rollout.actions),
            t(rollout.log_probs),
            t(rollout.values),
            t(rollout.rewards),
            t(rollout.dones),
            t(rollout.timeouts),
            t(rollout.last_values),
            self.ppo.config,
        )
        with self.lock:
            self.batches.append(batch)
            self.batch_lags.append(lag)
            self.lags[lag] += 1
            self.diagnostics.count("chunks_accepted")
            episodes = zip(rollout.episode_successes, rollout.episode_returns, rollout.episode_lengths, strict=True)
            for episode in episodes:
                self.episodes.add_episode(*episode)
            self.hand_over_batch()

    def hand_over_batch(self) -> None:
        """With self.lock held: once samples_per_update samples wait and no update runs, they go to the update
        thread as one batch (taken off the pending list at once, so that no failure can leave them there)."""
        if self.updating or self.done or sum(len(b) for b in self.batches) < self.config.samples_per_update:
            return
        self.updating = True
        self.updates.put((self.batches, self.batch_lags))
        self.batches, self.batch_lags = [], []

    def run_updates(self) -> None:
        """The update thread: PPO updates, weights, metrics, checkpoints and the final evaluation run here, so that
        the executor goes on receiving chunks; anything that fails here is an internal failure (node.fail)."""
        try:
            if self.done:
                self.finish()
                return
            while (job := self.updates.get()) is not None:
                self.update(*job)
                with self.lock:
                    self.updating = False
                    self.hand_over_batch()
        except Exception as error:
            if not self.context.ok():
                return  # stopped in the middle of an update: its publishers are gone, nothing failed
            self.fail(error, "in the learner's update thread (PPO update, weights, metrics, checkpoint or evaluation)")

    def budget_trained(self) -> bool:
        # The learning-rate schedule ends after num_iterations updates (total_steps // samples_per_update), as the
        # one-process trainer's does: a remainder of the budget smaller than an update is not trained on.
        return self.state.updates >= self.num_iterations or self.state.global_step >= self.config.total_steps

    def update(self, batches: list[Batch], lags: list[int]) -> None:
        last_update = self.last_update
        assert last_update is not None  # on_rollout sets it with the first chunk
        batch = Batch.concat(batches)
        before = PPOSnapshot.of(self.ppo)
        started = time.monotonic()
        losses = self.ppo.update(batch)
        update_s = time.monotonic() - started
        broken = non_finite_tensors(self.ppo.actor_critic.state_dict())
        if broken:
            # Finite chunks can still overflow an update (a log-probability far below the policy's makes an
            # infinite ratio); the chunks are unauthenticated, so that is bad input: undone, and the batch dropped.
            before.restore(self.ppo)
            self.diagnostics.count("updates_undone")
            self.get_logger().error(
                f"an update on {len(batch)} samples made non-finite {broken[:3]}...: undone, the batch dropped"
            )
            return
        self.state.version += 1
        self.state.updates += 1
        self.state.global_step += len(batch)
        finished = self.budget_trained()
        if finished:
            with self.lock:
                self.done = True  # before the last weights go out: chunks made with them are not for this run
        self.publish_weights()
        now = time.monotonic()
        self.state.train_seconds += now - last_update
        with self.lock:
            episode_means = self.episodes.means()
        row = {
            "global_step": self.state.global_step,
            "iteration": self.state.updates,
            "version": self.state.version,
            **episode_means,
            **losses,
            "charts/SPS": len(batch) / (now - last_update),
            "time/update_seconds": update_s,
            "time/train_seconds": self.state.train_seconds,
            "policy_lag/mean": float(np.mean(lags)),
            "policy_lag/max": float(max(lags)),
            "chunks/dropped_lag": float(self.diagnostics.counters["chunks_dropped_lag"]),
        }
        self.last_update = now
        self.log.write(row)
        self.metrics_pub.publish(
            metrics_msg(
                "learner",
                self.state.global_step,
                self.state.version,
                {k: v for k, v in row.items() if isinstance(v, float)},
            )
        )
        self.diagnostics.set("policy_version", self.state.version)
        with self.lock:
            lag_counts = dict(self.lags)
        for lag, n in lag_counts.items():
            self.diagnostics.set(f"policy_lag_chunks/{lag}", n)
        self.diagnostics.publish(self.state.global_step, self.state.version)
        mean_sps = self.state.global_step / max(self.state.train_seconds, 1e-9)
        print(
            progress_line(
                "learner",
                self.state.updates,
                self.num_iterations,
                self.state.global_step,
                self.config.total_steps,
                mean_sps,
                row,
            )
            + f" | version {self.state.version} | lag {row['policy_lag/mean']:.2f}",
            flush=True,
        )
        if self.state.updates % self.config.checkpoint_every == 0 or finished:
            self.save()
        if finished:
            self.finish()

    def publish_diagnostics(self) -> None:
        self.diagnostics.publish(self.state.global_step, self.state.version)

    def save(self) -> None:
        save_checkpoint(
            self.run_dir / "checkpoints" / f"iter_{self.state.updates:06d}",
            self.ppo,
            {**asdict(self.state), "learner_config": asdict(self.config)},
        )
        plot_learning_curve(
            read_metrics(self.log.jsonl_path),
            self.run_dir / "learning_curve.png",
            f"{self.config.task} ({self.config.obs_kind}, ROS graph)",
        )

    def finish(self) -> None:
        """Final deterministic evaluation in this process, then stop the node (exit 0: the run is done)."""
        c = self.config
        summary = {
            "task": c.task,
            "obs_kind": c.obs_kind,
            "env_steps": self.state.global_step,
            "iterations": self.state.updates,
            "train_seconds": round(self.state.train_seconds, 1),
        }
        if c.eval_episodes > 0:
            self.get_logger().info(f"final evaluation: {c.eval_episodes} episodes, deterministic actions")
        final_evaluation(
            self.run_dir,
            summary,
            lambda: make_sim_env(
                c.task,
                c.eval_envs,
                c.image_size if self.encoder else 0,
                self.ppo.config.seed + EVAL_SEED_OFFSET,
                c.eval_workers,
            ),
            deterministic_policy(self.ppo.actor_critic.eval(), PolicyObservation(c.obs_kind, self.encoder, c.pooling)),
            c.eval_episodes,
            "learner",
        )
        self.diagnostics.publish(self.state.global_step, self.state.version)
        self.finish_work()  # run_node's loop ends; the process exits 0

    def destroy_node(self):
        self.updates.put(None)
        # A daemon thread that is still in torch's or rclpy's C++ code when the interpreter finalizes aborts the
        # process (pybind11's GIL release unwinds through pthread_exit: pytorch/pytorch#38228). One that runs on
        # past this is still ended by run_node's deadline.
        self.update_thread.join(timeout=CLEAN_UP_DEADLINE_S / 2)
        super().destroy_node()


def main() -> int:
    return run_node(LearnerNode)


if __name__ == "__main__":
    sys.exit(main())
