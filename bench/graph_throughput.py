"""Throughput of the ROS graph against the same work in one process, side by side in one run.

    nice -n 10 .venv/bin/python bench/graph_throughput.py --encoder random --seconds 40
    .venv/bin/python bench/graph_throughput.py --encoder default --pooling map     # tokens through the graph

1. one process: sim (num_sims worker processes x envs_per_sim envs) -> encoder -> policy, lock step;
2. the graph under deploy/supervisor.py: num_sims sim nodes, one encoder node, actors, learner (no updates:
   samples_per_update is out of reach, so both sides do the same work), rates read from the nodes'
   diagnostics files; also the per-step latency (sim publish -> actions back) p50/p99;
3. the encoder node alone, driven by this process as num_sims lock-step sims as fast as it answers, against
   the same encoder's offline forward on batches of the same size.
Prints one JSON line: env steps/s both ways and their ratio (goal >= 0.95), encoder images/s both ways and
their ratio (goal >= 0.9), step latency. With a token pooling (--pooling map or keypoints) the policy pools the
patch tokens itself: the encoder node sends TokenBatch, the offline encoder makes tokens, and the actors' chunks
carry them.
"""

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench.machine import cpu_description  # noqa: E402
from bench.supervised import start_supervisor  # noqa: E402
from learner.rl.config import POOLINGS, encoder_output  # noqa: E402


def one_process(args) -> float:
    """Env steps/s of sim -> encoder -> policy in this process (the sim split over num_sims workers)."""
    from learner.rl.actor_critic import ActorCritic, pixels_spec
    from learner.rl.observation import PolicyObservation
    from learner.vision.encoder import load_encoder
    from sim import EnvConfig, make_vec_env

    torch.set_num_threads(1)
    encoder = load_encoder(args.encoder)
    n = args.num_sims * args.envs_per_sim
    env = make_vec_env(
        EnvConfig(task=args.task, num_envs=n, image_size=args.image_size, seed=0), num_workers=args.num_sims
    )
    policy = ActorCritic(pixels_spec(env.action_dim, env.proprio_dim, encoder, args.pooling))
    to_obs = PolicyObservation("pixels", encoder, args.pooling)
    try:
        obs = to_obs(env.reset())
        steps, started = 0, None
        deadline = time.monotonic() + args.warmup + args.seconds
        while time.monotonic() < deadline:
            if started is None and time.monotonic() > deadline - args.seconds:
                started, steps = time.monotonic(), 0
            with torch.no_grad():
                actions, _, _ = policy.act(obs)
            raw, _, _, _ = env.step(actions.clamp(-1, 1).numpy())
            obs = to_obs(raw)
            steps += n
        return steps / (time.monotonic() - started)
    finally:
        env.close()


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def total_env_steps(sims: list[Path]) -> float:
    """Env steps of all sim nodes so far, from their diagnostics files."""
    return sum(read_json(p).get("counters/env_steps", 0.0) for p in sims)


@contextlib.contextmanager
def supervised_graph(config: dict, run_dir: Path, num_sims: int, warmup: float, stop_timeout: float = 60.0):
    """Runs `config`'s graph under deploy/supervisor.py in `run_dir`; yields the sim nodes' diagnostics paths once
    every sim node steps and `warmup` seconds have passed; stops the graph (SIGINT) on exit."""
    supervisor = start_supervisor(config, run_dir)
    sims = [run_dir / "metrics" / "diagnostics" / f"sim{k}_sim.json" for k in range(num_sims)]
    try:
        deadline = time.monotonic() + 120
        while total_env_steps(sims) == 0 and time.monotonic() < deadline:  # processes start, actors get weights
            time.sleep(0.5)
        time.sleep(warmup)
        yield sims
    finally:
        supervisor.send_signal(signal.SIGINT)
        supervisor.wait(timeout=stop_timeout)


def graph(args, work: Path) -> dict:
    """Env steps/s of the graph, from the sim nodes' diagnostics over the measuring window."""
    run_dir = work / "graph"
    config = {
        "task": args.task,
        "obs_kind": "pixels",
        "num_sim_nodes": args.num_sims,
        "envs_per_sim_node": args.envs_per_sim,
        "image_size": args.image_size,
        "encoder": args.encoder,
        "pooling": args.pooling,
        "recorder": False,
        "domain_id": int(os.environ["ROS_DOMAIN_ID"]),
        "learner": {"total_steps": 10**9, "samples_per_update": 10**8, "eval_episodes": 0},
        "parameters": {
            "sim": {"diagnostics_period_s": 1.0, "publish_views": args.views},
            "actor": {"diagnostics_period_s": 1.0},
            "encoder": {"diagnostics_period_s": 1.0, "max_batch": args.num_sims * args.envs_per_sim},
        },
    }
    with supervised_graph(config, run_dir, args.num_sims, args.warmup) as sims:
        t0, s0 = time.monotonic(), total_env_steps(sims)
        time.sleep(args.seconds)
        t1, s1 = time.monotonic(), total_env_steps(sims)
        figures = [read_json(p) for p in sims]
        encoder = read_json(run_dir / "metrics" / "diagnostics" / "encoder.json")
    return {
        "env_steps_per_s": (s1 - s0) / (t1 - t0),
        "step_latency_p50_ms": 1e3 * float(np.mean([f.get("step_latency_s/p50", np.nan) for f in figures])),
        "step_latency_p99_ms": 1e3 * float(np.mean([f.get("step_latency_s/p99", np.nan) for f in figures])),
        "encoder_batch_mean": encoder.get("batch_images/mean"),
        "action_mismatches": sum(f.get("counters/action_mismatches", 0) for f in figures),
    }


def encoder_node(args, work: Path) -> float:
    """Images/s of the encoder node when num_sims lock-step senders feed it as fast as it answers."""
    import rclpy
    from precontrol_interfaces.msg import EmbeddingBatch, ImageBatch, TokenBatch
    from rclpy.executors import SingleThreadedExecutor

    from msgs_py.steps import image_batch_msg
    from msgs_py.topics import EMBEDDINGS, IMAGES, TOKENS
    from nodes.graph import STEP_QOS

    tokens = encoder_output(args.pooling) == "tokens"

    namespaces = [f"/bench{k}" for k in range(args.num_sims)]
    env = {k: v for k, v in os.environ.items() if k != "_ROS_WHEELS_BOOTSTRAP_COMPLETE"}
    env.update(ROS_LOG_DIR=str(work / "log"), PYTHONPATH=str(REPO), PRECONTROL_RUN_DIR=str(work))
    node = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "nodes.encoder_node",
            "--ros-args",
            "-p",
            f"encoder:={args.encoder}",
            "-p",
            f"sim_namespaces:={json.dumps(namespaces)}",
            "-p",
            f"max_batch:={args.num_sims * args.envs_per_sim}",
            "-p",
            f"output:={encoder_output(args.pooling)}",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    rclpy.init()
    bench = rclpy.create_node("encoder_bench")
    executor = SingleThreadedExecutor()
    executor.add_node(bench)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (args.envs_per_sim, args.image_size, args.image_size, 3), dtype=np.uint8)
    publishers = {ns: bench.create_publisher(ImageBatch, f"{ns}/{IMAGES}", STEP_QOS) for ns in namespaces}
    sequence = {ns: 0 for ns in namespaces}
    answered = {"images": 0}

    def send(ns):
        publishers[ns].publish(image_batch_msg(sequence[ns], images))

    def on_embeddings(ns, msg):
        answered["images"] += msg.num_envs
        sequence[ns] += 1
        send(ns)

    answer_type, answer_topic = (TokenBatch, TOKENS) if tokens else (EmbeddingBatch, EMBEDDINGS)
    for ns in namespaces:
        bench.create_subscription(answer_type, f"{ns}/{answer_topic}", lambda m, ns=ns: on_embeddings(ns, m), STEP_QOS)
    try:
        deadline = time.monotonic() + 60
        while answered["images"] == 0 and time.monotonic() < deadline:
            for ns in namespaces:
                send(ns)
            for _ in range(10):
                executor.spin_once(timeout_sec=0.1)
        t_end = time.monotonic() + args.warmup
        while time.monotonic() < t_end:
            executor.spin_once(timeout_sec=0.1)
        count0, t0 = answered["images"], time.monotonic()
        while time.monotonic() < t0 + args.seconds:
            executor.spin_once(timeout_sec=0.1)
        return (answered["images"] - count0) / (time.monotonic() - t0)
    finally:
        node.send_signal(signal.SIGINT)
        node.wait(timeout=30)
        executor.shutdown()
        bench.destroy_node()
        rclpy.shutdown()


def offline_encoder(args) -> float:
    from learner.vision.encoder import load_encoder

    torch.set_num_threads(1)
    encoder = load_encoder(args.encoder)
    batch = np.random.default_rng(0).integers(
        0, 255, (args.num_sims * args.envs_per_sim, args.image_size, args.image_size, 3), dtype=np.uint8
    )
    images, started = 0, None
    deadline = time.monotonic() + args.warmup + args.seconds
    while time.monotonic() < deadline:
        if started is None and time.monotonic() > deadline - args.seconds:
            started, images = time.monotonic(), 0
        if encoder_output(args.pooling) == "tokens":
            encoder.encode_tokens(batch)
        else:
            encoder.encode(batch)
        images += len(batch)
    return images / (time.monotonic() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="FrankaReach")
    parser.add_argument("--num-sims", type=int, default=2)
    parser.add_argument("--envs-per-sim", type=int, default=16)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--encoder", default="random")
    parser.add_argument("--pooling", default="embedding", choices=POOLINGS, help="the policy's (PolicySetup.pooling)")
    parser.add_argument("--seconds", type=float, default=30.0, help="measuring window of each part")
    parser.add_argument("--warmup", type=float, default=5.0)
    parser.add_argument(
        "--views",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="sim nodes publish the per-env camera and joint topics",
    )
    args = parser.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(np.random.default_rng().integers(1, 101)))
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    with tempfile.TemporaryDirectory(prefix="graph_bench_") as tmp:
        work = Path(tmp)
        reference = one_process(args)
        ros = graph(args, work)
        offline = offline_encoder(args)
        node = encoder_node(args, work)
    print(
        json.dumps(
            {
                "bench": "graph_throughput",
                "task": args.task,
                "num_sims": args.num_sims,
                "envs_per_sim": args.envs_per_sim,
                "image_size": args.image_size,
                "encoder": args.encoder,
                "pooling": args.pooling,
                "cpu": cpu_description(),
                "one_process_env_steps_per_s": round(reference, 1),
                "graph_env_steps_per_s": round(ros["env_steps_per_s"], 1),
                "graph_vs_one_process": round(ros["env_steps_per_s"] / reference, 3),
                "step_latency_p50_ms": round(ros["step_latency_p50_ms"], 2),
                "step_latency_p99_ms": round(ros["step_latency_p99_ms"], 2),
                "graph_encoder_batch_mean": ros["encoder_batch_mean"],
                "action_mismatches": ros["action_mismatches"],
                "offline_encoder_images_per_s": round(offline, 1),
                "encoder_node_images_per_s": round(node, 1),
                "encoder_node_vs_offline": round(node / offline, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
