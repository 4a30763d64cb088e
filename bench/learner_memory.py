"""Memory of the learner node's work loop without ROS: RSS against PPO updates, as the node does them.

    .venv/bin/python bench/learner_memory.py [--updates 700] [--warmup 100]

The node's pattern: rollout chunks become batches in one thread (the executor), and another thread (the update
thread) joins them, snapshots the policy, runs the PPO update and writes a metrics row, with a checkpoint and the
learning-curve PNG every 10 updates. The chunks hold random pixel-policy observations (the CPU default's
embedding and FrankaReach's proprioception), 2 chunks of 32 steps x 16 envs per update; heap retention as in every
node (learner.heap). A 1-hour soak took 6.8% RSS growth in the learner; this isolates it from the graph. Prints one
JSON line: RSS every 50 updates after the warm-up, and KiB of RSS growth per update.
"""

import argparse
import copy
import dataclasses
import gc
import json
import queue
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.machine import cpu_description  # noqa: E402
from bench.writer_memory import rss_mib  # noqa: E402
from learner.heap import retain_freed_memory  # noqa: E402
from learner.metrics import MetricsLog, plot_learning_curve, read_metrics  # noqa: E402
from learner.rl.actor_critic import ActorCritic, ActorCriticSpec  # noqa: E402
from learner.rl.checkpoint import save_checkpoint  # noqa: E402
from learner.rl.config import PPOConfig  # noqa: E402
from learner.rl.ppo import PPO  # noqa: E402
from learner.rl.rollout import Batch, make_batch  # noqa: E402

HORIZON, ENVS, CHUNKS_PER_UPDATE, CHECKPOINT_EVERY = 32, 16, 2, 10
SPEC = ActorCriticSpec("pixels", 9, embed_dim=192, proprio_dim=18, init_std=0.3)


def chunk(config: PPOConfig) -> Batch:
    """One actor's chunk as the node receives it: observations decoded from message bytes, then make_batch."""
    t, n = HORIZON, ENVS
    obs = {}
    for key, (size,) in SPEC.obs_shapes.items():
        wire = np.random.randn(t * n * size).astype(np.float32).tobytes()
        obs[key] = torch.as_tensor(np.frombuffer(wire, np.float32).reshape(t, n, size).copy())
    r = torch.randn
    zeros = torch.zeros(t, n)
    return make_batch(obs, r(t, n, SPEC.action_dim), r(t, n), r(t, n), r(t, n), zeros, zeros, r(n), config)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=700)
    parser.add_argument("--warmup", type=int, default=100, help="updates before the RSS baseline")
    args = parser.parse_args()
    if args.updates < args.warmup + 50:
        parser.error("--updates must be at least --warmup + 50: RSS is read every 50 updates after the warm-up")
    retain_freed_memory()
    torch.set_num_threads(1)
    config = dataclasses.replace(PPOConfig(), num_iterations=args.updates)
    ppo = PPO(ActorCritic(SPEC), config)
    jobs: queue.SimpleQueue[list[Batch] | None] = queue.SimpleQueue()
    finished: queue.SimpleQueue[bool] = queue.SimpleQueue()
    points: list[dict] = []

    def receive() -> None:
        for _ in range(args.updates):
            jobs.put([chunk(config) for _ in range(CHUNKS_PER_UPDATE)])
            finished.get()  # one update at a time, as the node hands them over
        jobs.put(None)

    with tempfile.TemporaryDirectory() as tmp:
        log = MetricsLog(Path(tmp) / "metrics", start_step=0)

        def update() -> None:
            baseline = 0.0
            updates = 0
            while (batches := jobs.get()) is not None:
                batch = Batch.concat(batches)
                policy = {name: tensor.clone() for name, tensor in ppo.actor_critic.state_dict().items()}
                optimizer = copy.deepcopy(ppo.optimizer.state_dict())
                losses = ppo.update(batch)
                del batch, batches, policy, optimizer
                updates += 1
                row = {"global_step": updates * CHUNKS_PER_UPDATE * HORIZON * ENVS, "iteration": updates}
                log.write({**row, "charts/success_rate": 0.0, "charts/episodic_return": 1.0, **losses})
                if updates % CHECKPOINT_EVERY == 0:
                    save_checkpoint(Path(tmp) / "checkpoints" / f"iter_{updates:06d}", ppo, row)
                    plot_learning_curve(read_metrics(log.jsonl_path), Path(tmp) / "learning_curve.png", "bench")
                if updates == args.warmup:
                    gc.collect()
                    baseline = rss_mib()
                if updates > args.warmup and updates % 50 == 0:
                    points.append({"update": updates, "rss_growth_mib": round(rss_mib() - baseline, 1)})
                    print(f"[learner_memory] update {updates}: {points[-1]['rss_growth_mib']} MiB", file=sys.stderr)
                finished.put(True)

        threads = [threading.Thread(target=receive), threading.Thread(target=update)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        log.close()
    growth_kib = points[-1]["rss_growth_mib"] * 1024
    print(
        json.dumps(
            {
                "bench": "learner_memory",
                "cpu": cpu_description(),
                "updates": args.updates,
                "warmup": args.warmup,
                "points": points,
                "rss_kib_per_update": round(growth_kib / (args.updates - args.warmup), 1),
            }
        )
    )


if __name__ == "__main__":
    main()
