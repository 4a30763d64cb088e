"""learner/deployment/bundle.py: export from a training run's checkpoint, verified load, refusals, the command line."""

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from policy_fixtures import FRANKA_JOINTS, bundle_command, make_run

from learner.deployment.bundle import BundleError, export_bundle, load_bundle, sha256_file, urdf_joint_limits
from learner.rl.actor_critic import ActorCritic, ActorCriticSpec
from learner.rl.checkpoint import load_policy, save_checkpoint
from learner.rl.config import PPOConfig
from learner.rl.ppo import PPO
from learner.rl.train import TrainConfig
from learner.vision.encoder import load_encoder

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bundle")
    return export_bundle(make_run(tmp / "run"), tmp / "bundle")


def test_bundle_is_self_contained_and_acts_like_the_checkpoint(bundle_dir):
    assert sorted(p.name for p in bundle_dir.iterdir()) == [
        "bundle.json",
        "encoder.safetensors",
        "manifest.json",
        "policy.safetensors",
    ]
    bundle = load_bundle(bundle_dir, precision="fp32", device="cpu")
    meta = bundle.meta
    assert meta["format_version"] == 2 and meta["task"] == "FrankaReach"
    assert meta["policy"]["kind"] == "actor_critic" and bundle.kind == "actor_critic"
    assert bundle.joint_names == FRANKA_JOINTS
    assert meta["observation"]["velocity_scale"] == 0.1
    assert meta["action"]["kind"] == "delta_joint_target" and meta["action"]["action_scale"] == 7.5
    assert meta["action"]["dt"] == pytest.approx(1 / 60)
    assert meta["action"]["speed_scale"] == [1.0] * 7 + [0.1] * 2
    assert meta["image"]["crop"] == "center_square" and meta["image"]["size"] == 64
    assert meta["training"]["train_config"]["encoder"] == "random" and meta["training"]["iteration"] == 3
    # The limits are the URDF's, which is where the simulator's proprio scaling takes them from.
    from sim.franka import FRANKA

    lower, upper = urdf_joint_limits(FRANKA.urdf_path, FRANKA.joints)
    np.testing.assert_array_equal(bundle.observation.lower, lower)
    # pybullet_data's panda.urdf: joint 7 to +-2.9671, wider than a real Panda's +-2.8973 (the node's margin).
    assert lower[6] == pytest.approx(-2.9671) and upper[7] == pytest.approx(0.04)

    # Same embedding as the encoder the run trained with, same action as the checkpoint's policy.
    rng = np.random.default_rng(0)
    encoder = load_encoder("random", precision="fp32", device="cpu")
    frame = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)  # wider than tall: the centre square is taken
    embedding = bundle.embed(frame)
    np.testing.assert_allclose(embedding, encoder.encode(frame[None, :, 16:80])[0], atol=1e-5)
    np.testing.assert_array_equal(bundle.embed(np.ascontiguousarray(frame[:, :, ::-1]), bgr=True), embedding)
    # A camera-sized frame: cropped and resized as the encoder's own preprocessing does.
    camera = np.repeat(np.repeat(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), 10, 0), 10, 1)  # 480x640
    assert bundle.encoder_input(camera).shape == (1, 64, 64, 3)
    np.testing.assert_allclose(bundle.embed(camera), encoder.encode(camera[None])[0], atol=1e-5)
    q = np.array([0.0, -0.79, 0.0, -2.1, 0.0, 2.09, -2.36, 0.035, 0.035])
    qd = rng.normal(size=9)
    proprio = bundle.observation.proprio(q, qd)
    assert proprio.shape == (18,) and np.all(np.abs(proprio[:9]) <= 1)
    np.testing.assert_allclose(proprio[9:], 0.1 * qd, rtol=1e-6)
    policy = load_policy(bundle.meta["provenance"]["checkpoint"])
    with torch.no_grad():
        expected = policy.act_deterministic(
            {"embedding": torch.from_numpy(embedding)[None], "proprio": torch.from_numpy(proprio)[None]}
        )[0].numpy()
    np.testing.assert_allclose(bundle.act(embedding, q, qd), expected, atol=1e-6)
    np.testing.assert_array_equal(bundle.act(embedding, q, qd), bundle.act(embedding, q, qd))  # deterministic
    np.testing.assert_allclose(bundle.action.delta(np.array([2.0] * 9)), [0.125] * 7 + [0.0125] * 2)


def copy_bundle(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for p in src.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
    return dst


def test_altered_missing_or_extra_files_are_refused(bundle_dir, tmp_path):
    altered = copy_bundle(bundle_dir, tmp_path / "altered")
    data = bytearray((altered / "policy.safetensors").read_bytes())
    data[-1] ^= 1
    (altered / "policy.safetensors").write_bytes(bytes(data))
    with pytest.raises(BundleError, match="policy.safetensors does not match its sha256"):
        load_bundle(altered)

    extra = copy_bundle(bundle_dir, tmp_path / "extra")
    (extra / "notes.txt").write_text("hi")
    with pytest.raises(BundleError, match="unlisted file notes.txt"):
        load_bundle(extra)

    missing = copy_bundle(bundle_dir, tmp_path / "missing")
    (missing / "encoder.safetensors").unlink()
    with pytest.raises(BundleError, match="missing encoder.safetensors"):
        load_bundle(missing)

    future = copy_bundle(bundle_dir, tmp_path / "future")
    manifest = json.loads((future / "manifest.json").read_text())
    (future / "manifest.json").write_text(json.dumps({**manifest, "format_version": 3}))
    with pytest.raises(BundleError, match=r"format version 3; this precontrol reads versions \[1, 2\]"):
        load_bundle(future)

    with pytest.raises(BundleError, match="has no manifest.json"):
        load_bundle(tmp_path)


def test_a_version_1_bundle_still_loads_as_an_actor_critic(bundle_dir, tmp_path):
    """Version 1 (before policy kinds): no policy.kind, format_version 1 in bundle.json and the manifest."""
    old = copy_bundle(bundle_dir, tmp_path / "v1")
    meta = json.loads((old / "bundle.json").read_text())
    del meta["policy"]["kind"]
    (old / "bundle.json").write_text(json.dumps({**meta, "format_version": 1}, indent=2))
    manifest = json.loads((old / "manifest.json").read_text())
    manifest["files"]["bundle.json"] = {
        "sha256": sha256_file(old / "bundle.json"),
        "bytes": (old / "bundle.json").stat().st_size,
    }
    (old / "manifest.json").write_text(json.dumps({**manifest, "format_version": 1}))
    v1, v2 = (load_bundle(d, precision="fp32", device="cpu") for d in (old, bundle_dir))
    assert v1.kind == "actor_critic" and v1.meta["format_version"] == 1
    frame = np.random.default_rng(1).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    q, qd = np.linspace(-1, 1, 9), np.zeros(9)
    np.testing.assert_array_equal(v1.act(v1.embed(frame), q, qd), v2.act(v2.embed(frame), q, qd))
    assert v1.summary() == v2.summary().replace(str(bundle_dir), str(old))
    # Version 2 must name the kind.
    unnamed = copy_bundle(old, tmp_path / "unnamed")
    (unnamed / "bundle.json").write_text(json.dumps({**meta, "format_version": 2}, indent=2))
    manifest["files"]["bundle.json"]["sha256"] = sha256_file(unnamed / "bundle.json")
    manifest["files"]["bundle.json"]["bytes"] = (unnamed / "bundle.json").stat().st_size
    (unnamed / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match=r"unknown policy kind None; known: \['actor_critic', 'bc'\]"):
        load_bundle(unnamed)


def test_export_refuses_oracle_policies_and_non_empty_targets(bundle_dir, tmp_path):
    run = tmp_path / "oracle_run"
    ppo = PPO(ActorCritic(ActorCriticSpec("oracle", 9, state_dim=27)), PPOConfig())
    save_checkpoint(
        run / "checkpoints" / "iter_000001",
        ppo,
        {"iteration": 1, "global_step": 1, "train_config": asdict(TrainConfig(obs_kind="oracle"))},
    )
    with pytest.raises(BundleError, match="only 'pixels' policies can be bundled"):
        export_bundle(run, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with pytest.raises(FileExistsError):
        export_bundle(Path(bundle_dir.parent / "run"), bundle_dir)


@pytest.mark.parametrize("pooling", ["map", "keypoints"])
def test_a_token_pooling_policy_is_bundled_and_acts_like_its_checkpoint(tmp_path, pooling):
    """A policy that pools the patch tokens itself (as the graph trains it with pooling "map") is bundled too: the
    bundle reads the frame's patch tokens on torch, pools them with the policy's trained head, and acts as the
    checkpoint does; an encoder runtime that outputs pooled embeddings only is refused."""
    bundle_dir = export_bundle(make_run(tmp_path / "run", pooling=pooling), tmp_path / "bundle")
    bundle = load_bundle(bundle_dir, precision="fp32", device="cpu")
    assert bundle.meta["policy"]["actor_critic"]["pooling"] == pooling
    assert "patch tokens" in bundle.meta["encoder"]["output"]
    frame = np.random.default_rng(1).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    features = bundle.embed(frame)
    assert features.shape == (128,)
    q, qd = np.array([0.0, -0.79, 0.0, -2.1, 0.0, 2.09, -2.36, 0.035, 0.035]), np.zeros(9)
    encoder = load_encoder("random", precision="fp32", device="cpu")
    tokens = torch.from_numpy(encoder.encode_tokens(frame[None])[:, 1:])
    proprio = torch.from_numpy(bundle.observation.proprio(q, qd)).float()[None]
    policy = load_policy(bundle.meta["provenance"]["checkpoint"])
    with torch.no_grad():
        expected = policy.act_deterministic({"tokens": tokens, "proprio": proprio})[0].numpy()
    np.testing.assert_allclose(bundle.act(features, q, qd), expected, atol=1e-6)
    fastest = load_bundle(bundle_dir, precision="fp32", device="cpu", runtime="fastest")
    assert fastest.encoder.runtime == "torch" and "pools the tokens" in fastest.runtime_note
    with pytest.raises(BundleError, match="outputs pooled embeddings only"):
        load_bundle(bundle_dir, precision="fp32", device="cpu", runtime="onnxruntime-int8")


def test_export_from_a_graph_learner_checkpoint(tmp_path):
    bundle = load_bundle(
        export_bundle(make_run(tmp_path / "run", iteration=4, graph=True), tmp_path / "bundle"),
        precision="fp32",
        device="cpu",
    )
    assert bundle.meta["task"] == "FrankaReach" and bundle.meta["encoder"]["source"] == "random"
    assert bundle.meta["training"]["iteration"] == 4 and bundle.meta["training"]["global_step"] == 128
    assert bundle.meta["training"]["train_config"]["samples_per_update"] == 32


def test_export_refuses_a_checkpoint_without_its_run_configuration(tmp_path):
    run = tmp_path / "run"
    ppo = PPO(ActorCritic(ActorCriticSpec("pixels", 9, embed_dim=192, proprio_dim=18)), PPOConfig())
    save_checkpoint(run / "checkpoints" / "iter_000001", ppo, {"iteration": 1, "global_step": 1})
    with pytest.raises(BundleError, match="neither a train_config .* nor a learner_config"):
        export_bundle(run, tmp_path / "out")


def test_command_line_export_and_verify(tmp_path):
    run = make_run(tmp_path / "run", iteration=2)
    make_run(tmp_path / "run", iteration=5)  # the newest checkpoint is the one exported
    out = tmp_path / "cli_bundle"
    result = bundle_command("export", "--run", str(run), "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "task FrankaReach, 9 joints" in result.stdout
    assert json.loads((out / "bundle.json").read_text())["training"]["iteration"] == 5
    (out / "bundle.json").write_text((out / "bundle.json").read_text().replace("FrankaReach", "FrankaPick"))
    result = bundle_command("verify", str(out))
    assert result.returncode == 1 and "bundle.json does not match its sha256" in result.stderr
