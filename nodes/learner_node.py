"""The learner node: PPO (learner.ppo, unchanged) on rollout chunks from all actors, weights out to them.

    python -m nodes.learner_node --ros-args -r __node:=learner -p task:=FrankaReach -p obs_kind:=oracle \
        -p total_steps:=200000 -p samples_per_update:=4096

- Publishes the initial policy as version 0, then version k after its k-th update, on
  /precontrol/policy_weights (reliable, transient_local: a late or restarted actor gets the newest), signed
  with the run's key (msgs_py/weights.py).
- Each chunk's lag is the learner's version minus the chunk's policy version; chunks past max_policy_lag
  (or from a version it never published) are dropped and counted. Once it holds samples_per_update
  accepted samples it runs one PPO update on all of them.
- Per update: a metrics row in <run>/metrics/metrics.jsonl and .csv (learner.metrics, the trainer's
  format), TrainingMetrics on /precontrol/metrics, a progress line; checkpoints in <run>/checkpoints.
- After num_iterations = total_steps // samples_per_update updates (or total_steps consumed samples): final
  checkpoint, learning_curve.png, a deterministic evaluation in this process (the trainer's evaluate, fresh
  envs) into <run>/eval.md / eval.json, then exit 0.
- resume "auto" continues from the newest checkpoint of the run directory (a restarted learner carries
  on); versions then jump by checkpoint_every so actors never take the new weights for replays.
The PPO fields (learner.ppo.PPOConfig) are ROS parameters too (its seed also seeds the initial policy and the
evaluation envs); num_iterations is derived from the budget.
"""
import dataclasses
import json
import os
import sys
import time
from collections import Counter, deque
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

from learner.actor_critic import ActorCritic, ActorCriticSpec
from learner.checkpoint import load_checkpoint, save_checkpoint
from learner.evaluate import evaluate
from learner.metrics import MetricsLog, plot_learning_curve, read_metrics, write_eval_summary
from learner.ppo import PPO, PPOConfig
from learner.rollout import Batch, make_batch
from learner.train import EVAL_SEED_OFFSET, PolicyObservation, deterministic_policy, make_sim_env, progress_line
from msgs_py.metrics import metrics_msg
from msgs_py.rollout import read_rollout
from msgs_py.weights import pack_weights
from msgs_py.weights_key import load_weights_key
from nodes.base import PrecontrolNode, declare_config, run_node
from nodes.diagnostics import Diagnostics
from nodes.graph import METRICS, METRICS_QOS, POLICY_WEIGHTS, ROLLOUT_QOS, ROLLOUTS, WEIGHTS_QOS
from precontrol_interfaces.msg import PolicyWeights, RolloutChunk, TrainingMetrics
from sim import EnvConfig
from sim.vec_env import EnvLayout


@dataclass
class LearnerNodeConfig:
    task: str = "FrankaReach"
    """sim task (sim.TASKS): fixes the policy's dimensions and the evaluation envs"""
    obs_kind: str = "pixels"
    """"pixels" or "oracle", as the actors"""
    encoder: str = "default"
    """encoder of the pixel policy (its final norm initialises the policy's; evaluation runs it)"""
    image_size: int = 64
    """camera image side of the evaluation envs (pixels): the sim nodes' image_size"""
    total_steps: int = 1_000_000
    """budget: consumed env steps (samples of accepted chunks); the learner stops after it"""
    samples_per_update: int = 8192
    """accepted samples that make one PPO batch (MVP: 256 envs x 32 steps)"""
    max_policy_lag: int = 2
    """chunks whose policy version is more than this many versions behind the learner's are dropped"""
    checkpoint_every: int = 25
    """updates between checkpoints (the last update is always saved)"""
    eval_episodes: int = 50
    """episodes of the final deterministic evaluation; 0: none"""
    eval_envs: int = 10
    """envs of the final evaluation"""
    eval_workers: int = 1
    """sim processes of the final evaluation"""
    torch_threads: int = 1
    """torch threads of the update (the sim nodes take the other cores)"""
    run_dir: str = ""
    """where metrics, checkpoints and the evaluation go; "" = $PRECONTROL_RUN_DIR, else runs/<time>-learner"""
    resume: str = "auto"
    """checkpoint stem to resume from; "auto" = the newest in <run_dir>/checkpoints if any; "" = never"""


def latest_checkpoint(run_dir: Path) -> Path | None:
    stems = sorted((run_dir / "checkpoints").glob("iter_*.json"))
    return stems[-1].with_suffix("") if stems else None


class LearnerNode(PrecontrolNode):
    def __init__(self):
        super().__init__("learner", LearnerNodeConfig)
        c = self.config
        self.ppo_config = declare_config(self, PPOConfig)
        torch.set_num_threads(c.torch_threads)
        self.key = load_weights_key()
        self.run_dir = Path(c.run_dir or os.environ.get("PRECONTROL_RUN_DIR") or
                            Path("runs") / f"{datetime.now(timezone.utc):%Y%m%d-%H%M%S}-learner")
        (self.run_dir / "metrics").mkdir(parents=True, exist_ok=True)
        self.encoder = None
        if c.obs_kind == "pixels":
            from learner.encoder import load_encoder  # only the pixel path needs the ViT
            self.encoder = load_encoder(c.encoder)
        self.num_iterations = max(1, c.total_steps // c.samples_per_update)
        self.state = {"global_step": 0, "version": 0, "updates": 0, "train_seconds": 0.0}
        resume = latest_checkpoint(self.run_dir) if c.resume == "auto" else (Path(c.resume) if c.resume else None)
        if resume is not None:
            self.ppo, saved = load_checkpoint(resume)
            self.state.update({k: saved[k] for k in self.state if k in saved})
            # Versions published after that checkpoint are lost with the old process; skip past them.
            self.state["version"] += c.checkpoint_every
            self.get_logger().info(f"resumed from {resume}: {self.state}")
        else:
            torch.manual_seed(self.ppo_config.seed)
            self.ppo = PPO(ActorCritic(self.policy_spec()), dataclasses.replace(
                self.ppo_config, num_iterations=self.num_iterations))
            if self.encoder is not None:
                self.ppo.actor_critic.load_final_norm(self.encoder.final_norm_state())
        self.log = MetricsLog(self.run_dir / "metrics")
        (self.run_dir / "metrics" / "learner_config.json").write_text(json.dumps(
            {"learner": asdict(c), "ppo": asdict(self.ppo.config)}, indent=2) + "\n")
        self.diagnostics = Diagnostics(self, "learner")
        self.lags: Counter[int] = Counter()
        self.batches: list[Batch] = []
        self.batch_lags: list[int] = []
        self.episodes = deque(maxlen=100)
        self.last_update: float | None = None
        self.done = False
        self.weights_pub = self.create_publisher(PolicyWeights, POLICY_WEIGHTS, WEIGHTS_QOS)
        self.metrics_pub = self.create_publisher(TrainingMetrics, METRICS, METRICS_QOS)
        self.subscribe(RolloutChunk, ROLLOUTS, self.on_rollout, ROLLOUT_QOS)
        self.publish_weights()
        self.get_logger().info(f"{c.task} {c.obs_kind}: {self.num_iterations} updates of {c.samples_per_update} "
                               f"samples, run directory {self.run_dir}")

    def policy_spec(self) -> ActorCriticSpec:
        c = self.config
        layout = EnvLayout.of(EnvConfig(task=c.task, image_size=0))
        if c.obs_kind == "oracle":
            return ActorCriticSpec("oracle", layout.action_dim, state_dim=layout.state_dim)
        return ActorCriticSpec("pixels", layout.action_dim, embed_dim=self.encoder.embed_dim,
                               proprio_dim=layout.proprio_dim)

    def publish_weights(self) -> None:
        spec = self.ppo.actor_critic.spec
        config = {"actor_critic": asdict(spec), "task": self.config.task,
                  "encoder": self.config.encoder if spec.obs_kind == "pixels" else ""}
        msg = pack_weights(self.ppo.actor_critic.state_dict(), self.state["version"], self.key, config)
        msg.header.stamp = self.get_clock().now().to_msg()
        self.weights_pub.publish(msg)

    def on_rollout(self, msg: RolloutChunk) -> None:
        self.diagnostics.count("chunks_received")
        if self.done:
            return
        if self.last_update is None:  # the clock starts with the first data, not with the process
            self.last_update = time.monotonic()
        lag = self.state["version"] - msg.policy_version
        if lag < 0 or lag > self.config.max_policy_lag:
            self.diagnostics.count("chunks_dropped_lag" if lag > 0 else "chunks_dropped_unknown_version")
            self.get_logger().warning(f"dropped a chunk of {msg.actor_id} at version {msg.policy_version} "
                                      f"(learner at {self.state['version']})", throttle_duration_sec=5.0)
            return
        rollout = read_rollout(msg)
        cfg = self.ppo.config
        t = torch.as_tensor
        self.batches.append(make_batch(
            {k: t(v) for k, v in rollout.obs.items()}, t(rollout.actions), t(rollout.log_probs), t(rollout.values),
            t(rollout.rewards), t(rollout.dones), t(rollout.timeouts), t(rollout.last_values),
            cfg.gamma, cfg.gae_lambda, cfg.bootstrap_on_timeout))
        self.batch_lags.append(lag)
        self.lags[lag] += 1
        self.diagnostics.count("chunks_accepted")
        self.episodes.extend(zip(rollout.episode_successes.tolist(), rollout.episode_returns.tolist(),
                                 rollout.episode_lengths.tolist()))
        if sum(len(b) for b in self.batches) >= self.config.samples_per_update:
            self.update()

    def update(self) -> None:
        batch, lags = Batch.concat(self.batches), self.batch_lags
        self.batches, self.batch_lags = [], []
        started = time.monotonic()
        losses = self.ppo.update(batch)
        update_s = time.monotonic() - started
        self.state["version"] += 1
        self.state["updates"] += 1
        self.state["global_step"] += len(batch)
        self.publish_weights()
        now = time.monotonic()
        self.state["train_seconds"] += now - self.last_update
        row = {"global_step": self.state["global_step"], "iteration": self.state["updates"],
               "version": self.state["version"], **self.episode_means(), **losses,
               "charts/SPS": len(batch) / (now - self.last_update), "time/update_seconds": update_s,
               "time/train_seconds": self.state["train_seconds"],
               "policy_lag/mean": float(np.mean(lags)), "policy_lag/max": float(max(lags)),
               "chunks/dropped_lag": float(self.diagnostics.counters["chunks_dropped_lag"])}
        self.last_update = now
        self.log.write(row)
        self.metrics_pub.publish(metrics_msg("learner", self.state["global_step"], self.state["version"],
                                             {k: v for k, v in row.items() if isinstance(v, float)}))
        self.diagnostics.set("policy_version", self.state["version"])
        for lag, n in self.lags.items():
            self.diagnostics.set(f"policy_lag_chunks/{lag}", n)
        self.diagnostics.publish(self.state["global_step"], self.state["version"])
        mean_sps = self.state["global_step"] / max(self.state["train_seconds"], 1e-9)
        print(progress_line(self.state["updates"], self.num_iterations, self.state["global_step"],
                            self.config.total_steps, mean_sps, row).replace("[train]", "[learner]", 1)
              + f" | version {self.state['version']} | lag {row['policy_lag/mean']:.2f}", flush=True)
        # The learning-rate schedule ends after num_iterations updates (total_steps // samples_per_update), as the
        # one-process trainer's does: a remainder of the budget smaller than an update is not trained on.
        finished = (self.state["updates"] >= self.num_iterations
                    or self.state["global_step"] >= self.config.total_steps)
        if self.state["updates"] % self.config.checkpoint_every == 0 or finished:
            self.save()
        if finished:
            self.finish()

    def episode_means(self) -> dict[str, float]:
        if not self.episodes:
            nan = float("nan")
            return {"charts/success_rate": nan, "charts/episodic_return": nan, "charts/episodic_length": nan}
        success, returns, lengths = (float(np.mean(column)) for column in zip(*self.episodes))
        return {"charts/success_rate": success, "charts/episodic_return": returns, "charts/episodic_length": lengths}

    def save(self) -> None:
        save_checkpoint(self.run_dir / "checkpoints" / f"iter_{self.state['updates']:06d}", self.ppo,
                        {**self.state, "learner_config": asdict(self.config)})
        plot_learning_curve(read_metrics(self.log.jsonl_path), self.run_dir / "learning_curve.png",
                            f"{self.config.task} ({self.config.obs_kind}, ROS graph)")

    def finish(self) -> None:
        """Final deterministic evaluation in this process, then stop the node (exit 0: the run is done)."""
        self.done = True
        c = self.config
        final = {"task": c.task, "obs_kind": c.obs_kind, "env_steps": self.state["global_step"],
                 "iterations": self.state["updates"], "train_seconds": round(self.state["train_seconds"], 1)}
        if c.eval_episodes > 0:
            self.get_logger().info(f"final evaluation: {c.eval_episodes} episodes, deterministic actions")
            env = make_sim_env(c.task, c.eval_envs, c.image_size if self.encoder else 0,
                               self.ppo.config.seed + EVAL_SEED_OFFSET, c.eval_workers)
            try:
                policy = deterministic_policy(self.ppo.actor_critic.eval(), PolicyObservation(c.obs_kind, self.encoder))
                result = evaluate(env, policy, c.eval_episodes)
            finally:
                env.close()
            final.update(episodes=result.num_episodes, success_rate=result.success_rate,
                         mean_return=result.mean_return, mean_length=result.mean_length)
            print(f"[learner] final evaluation over {result.num_episodes} episodes: success "
                  f"{result.success_rate:.3f}, return {result.mean_return:.1f} -> {self.run_dir / 'eval.md'}",
                  flush=True)
        write_eval_summary(self.run_dir, {"final (deterministic)": final})
        self.diagnostics.publish(self.state["global_step"], self.state["version"])
        import rclpy
        rclpy.try_shutdown()  # run_node's loop ends; the process exits 0


def main() -> int:
    return run_node(LearnerNode)


if __name__ == "__main__":
    sys.exit(main())
