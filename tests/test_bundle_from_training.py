"""A bundle exported from a real (tiny) precontrol-train run reproduces what the policy saw in simulation:
the same embedding of a rendered frame, the same proprio from the same joint readings, the same action. The run
trains an asymmetric critic: the bundle serves the actor, which needs no simulator state."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_fixtures import bundle_command

from learner.deployment.bundle import load_bundle
from learner.rl.checkpoint import load_policy
from learner.vision.encoder import load_encoder

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(400)
def test_exported_training_run_matches_the_simulator(tmp_path, vec_env):
    run, out = tmp_path / "run", tmp_path / "bundle"
    train = [
        sys.executable,
        "-m",
        "learner.rl.train",
        "--task",
        "FrankaReach",
        "--obs-kind",
        "pixels",
        "--encoder",
        "random",
        "--num-envs",
        "2",
        "--num-workers",
        "1",
        "--horizon",
        "8",
        "--total-steps",
        "16",
        "--eval-episodes",
        "1",
        "--eval-envs",
        "1",
        "--asymmetric-critic",
        "--run-dir",
        str(run),
    ]
    result = subprocess.run(train, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    result = bundle_command("export", "--run", str(run), "--out", str(out))
    assert result.returncode == 0, result.stderr
    bundle = load_bundle(out, precision="fp32", device="cpu")
    assert bundle.meta["training"]["iteration"] == 1
    assert bundle.meta["policy"]["actor_critic"]["critic_state_dim"] > 0

    env = vec_env(task="FrankaReach", num_envs=1, image_size=bundle.encoder.image_size, seed=3)
    env.reset()
    obs, *_ = env.step(np.full((1, env.action_dim), 0.5, np.float32))
    assert bundle.joint_names == tuple(env.joint_names)
    frame = obs.image[0]
    embedding = bundle.embed(frame)
    np.testing.assert_allclose(
        embedding, load_encoder("random", precision="fp32", device="cpu").encode(obs.image)[0], atol=1e-5
    )
    proprio = bundle.observation.proprio(obs.joint_position[0], obs.joint_velocity[0])
    np.testing.assert_allclose(proprio, obs.proprio[0], atol=1e-5)
    policy = load_policy(run / "checkpoints" / "iter_000001")
    with torch.no_grad():
        expected = policy.act_deterministic(
            {"embedding": torch.from_numpy(embedding)[None], "proprio": torch.from_numpy(obs.proprio)}
        )[0].numpy()
    np.testing.assert_allclose(bundle.act(embedding, obs.joint_position[0], obs.joint_velocity[0]), expected, atol=1e-5)
