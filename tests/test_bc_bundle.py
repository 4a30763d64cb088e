"""A BC policy of the pre-trained vision model benchmark as a policy bundle (learner.deployment.bundle
export_bc_bundle): exported from a benchmark run's two files, verified, loaded, acting on real rendered frames
exactly as the benchmark's policy does; refusals (another encoder, a tampered file, a runtime without tokens);
the command line; and the policy node driving the stand-in robot with it, each a real process over real DDS.
"""

import json
import warnings
from dataclasses import asdict
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from policy_fixtures import FRANKA_JOINTS, make_arm_key
from policy_probe import STOPPED, Probe, start_policy_node, start_standin, stop
from safetensors.torch import load_file, save_file
from test_policy_node import (
    HOME,
    MIN_PERIOD_FRACTION,
    NODE_PARAMS,
    RATE,
    assert_within_motion_limits,
    limits,
)

from learner.benchmark.bc import BCConfig, BCData, BCPolicy, PolicyShape, train_bc
from learner.benchmark.features import NamedEncoder, encoder_hash, load_named_encoder
from learner.benchmark.pvm import Cell, PVMBenchConfig
from learner.deployment.bundle import BundleError, export_bc_bundle, load_bundle, sha256_file, task_layout
from learner.deployment.bundle import main as bundle_main
from learner.vision.encoder import load_encoder
from learner.vision.loading import PRETRAINED_DIR

BIAS = [0.0, 0.0, 0.0, 3.0, 0.0, 0.0, -3.0, 0.0, 0.0]  # joint 4 up, joint 7 down, at full speed (as the PPO test)


def write_cell(out: Path, cell: Cell, policy: BCPolicy, named: NamedEncoder) -> Path:
    """A finished benchmark run's two files as learner.benchmark.pvm.run_cell writes them: the result JSON (its
    closed-loop evaluation figures made up: the export reads only the cell, the shape and the hash) and the
    policy's state dict beside it."""
    path = cell.path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in policy.state_dict().items()}, str(path.with_suffix(".safetensors")))
    evaluation = {"step": 20, "success": 0.0, "loss": 0.1, "episodes": 1, "successes": 0, "ci95": [0.0, 0.793]}
    result = {
        "cell": asdict(cell),
        "protocol": PVMBenchConfig().protocol(),
        "encoder_sha256": named.sha256,
        "demonstrations": {"episodes": 1, "attempts": 1, "steps": 6},
        "best_step": 20,
        "best_success": 0.0,
        "best_ci95": [0.0, 0.793],
        "final_success": 0.0,
        "curve": [evaluation],
        "train_seconds": 0.1,
        "eval_seconds": 0.1,
        "policy_shape": asdict(policy.shape),
    }
    path.write_text(json.dumps(result, indent=1))
    return path


@pytest.fixture(scope="module")
def bc(tmp_path_factory):
    """Real FrankaReach frames, and two benchmark runs on the shipped encoder, each trained a few BC steps on
    those frames: MAP pooling with proprioception (its head biased to push joint 4 up and joint 7 down, for
    the node) and CLS pooling on the image alone; both exported."""
    from sim import EnvConfig, make_vec_env  # pybullet: only where frames are rendered

    tmp = tmp_path_factory.mktemp("bc_bundle")
    env = make_vec_env(EnvConfig(task="FrankaReach", num_envs=2, image_size=64, seed=3), num_workers=1)
    rng = np.random.default_rng(0)
    frames, positions, velocities, actions = [], [], [], []
    try:
        env.reset()
        for _ in range(3):
            action = rng.uniform(-1, 1, (2, env.action_dim)).astype(np.float32)
            obs, *_ = env.step(action)
            frames.append(obs.image)
            positions.append(obs.joint_position)
            velocities.append(obs.joint_velocity)
            actions.append(action)
    finally:
        env.close()
    data = SimpleNamespace(
        frames=np.concatenate(frames),
        q=np.concatenate(positions),
        qd=np.concatenate(velocities),
        actions=np.concatenate(actions),
    )
    encoder = load_encoder("default", precision="fp32", device="cpu")
    named = NamedEncoder("default", encoder, encoder_hash(encoder.vit))
    tokens = torch.from_numpy(encoder.encode_tokens(data.frames)).half()
    cells, bundles = {}, {}
    for which, pooling, proprio, bias in (("map", "map", True, BIAS), ("cls", "cls", False, None)):
        torch.manual_seed(0)
        shape = PolicyShape(pooling, encoder.embed_dim, 9, 9 if proprio else 0, (64, 32), 4)
        policy = BCPolicy(shape, encoder.final_norm_state())
        bc_data = BCData(
            tokens, torch.from_numpy(data.actions), torch.from_numpy(data.q.astype(np.float32)) if proprio else None
        )
        cfg = BCConfig(steps=20, batch_size=4)
        train_bc(policy, bc_data, cfg, [20], lambda step, p: 0.0, seed=0, log=lambda s: None)
        last = policy.mlp[-1]
        assert isinstance(last, torch.nn.Linear)
        if bias is not None:
            with torch.no_grad():
                last.bias.add_(torch.tensor(bias))
        cells[which] = write_cell(tmp / "pvm", Cell("FrankaReach", "default", pooling, 0), policy, named)
        bundles[which] = export_bc_bundle(cells[which], tmp / f"bundle_{which}")
    return SimpleNamespace(tmp=tmp, encoder=encoder, named=named, cells=cells, bundles=bundles, **vars(data))


def cell_policy(cell_json: Path) -> BCPolicy:
    """The run's policy as the benchmark holds it: its shape and state dict from the two files."""
    fields = json.loads(cell_json.read_text())["policy_shape"]
    policy = BCPolicy(PolicyShape(**{**fields, "hidden_sizes": tuple(fields["hidden_sizes"])}))
    policy.load_state_dict(load_file(str(cell_json.with_suffix(".safetensors"))))
    return policy.eval()


@pytest.mark.parametrize("which", ["map", "cls"])
def test_bc_bundle_acts_as_the_benchmark_policy_on_rendered_frames(bc, which):
    bundle = load_bundle(bc.bundles[which], precision="fp32", device="cpu")
    meta, policy = bundle.meta, cell_policy(bc.cells[which])
    assert meta["format_version"] == 2 and meta["policy"]["kind"] == "bc" and bundle.kind == "bc"
    assert meta["policy"]["bc_policy"] == json.loads(json.dumps(asdict(policy.shape)))
    assert meta["encoder"]["sha256"] == bc.named.sha256
    assert meta["encoder"]["source_sha256"] == sha256_file(PRETRAINED_DIR / "encoder.safetensors")
    assert meta["training"]["cell"] == {"task": "FrankaReach", "encoder": "default", "pooling": which, "seed": 0}
    # The same layout and action semantics as a PPO bundle of the task; only the proprio's meaning differs.
    layout = task_layout("FrankaReach")
    assert meta["action"] == json.loads(json.dumps(layout["action"])) and bundle.joint_names == FRANKA_JOINTS
    assert meta["observation"]["lower"] == layout["observation"]["lower"]

    # What the benchmark's closed-loop evaluation computes (closed_loop.policy_fn): the policy on all tokens
    # and the joint positions, in radians.
    proprio = torch.from_numpy(bc.q.astype(np.float32)) if policy.shape.proprio_dim else None
    with torch.no_grad():
        tokens = torch.from_numpy(bc.encoder.encode_tokens(bc.frames))
        expected = policy(tokens, proprio).numpy()
        features = policy.features(tokens).numpy()
    for i, frame in enumerate(bc.frames):
        embedding = bundle.embed(frame)
        assert embedding.shape == (192,) and embedding.dtype == np.float32
        np.testing.assert_allclose(embedding, features[i], atol=1e-5)
        np.testing.assert_allclose(bundle.act(embedding, bc.q[i], bc.qd[i]), expected[i], atol=1e-5)
    embedding = bundle.embed(bc.frames[0])
    action = bundle.act(embedding, bc.q[0], bc.qd[0])
    np.testing.assert_array_equal(bundle.act(embedding, bc.q[0], bc.qd[0]), action)  # deterministic
    np.testing.assert_array_equal(bundle.act(embedding, bc.q[0], bc.qd[0] + 5.0), action)  # velocities unused
    moved = bundle.act(embedding, bc.q[0] + 0.2, bc.qd[0])
    assert not np.allclose(moved, action) if policy.shape.proprio_dim else np.array_equal(moved, action)
    # A camera-sized bgr8 frame: the centre square, resized, as the benchmark's encoder preprocesses it.
    camera = np.repeat(np.repeat(bc.frames[1], 8, 0), 10, 1)  # 512 x 640
    with torch.no_grad():
        reference = policy.features(torch.from_numpy(bc.encoder.encode_tokens(camera[None])))[0].numpy()
    np.testing.assert_allclose(bundle.embed(np.ascontiguousarray(camera[..., ::-1]), bgr=True), reference, atol=1e-5)
    assert (
        f"BC policy ({which} pooling" in bundle.summary() and f"FrankaReach/default/{which}/seed0" in bundle.summary()
    )


def test_bc_bundle_runs_its_encoder_on_torch(bc):
    fastest = load_bundle(bc.bundles["cls"], precision="fp32", device="cpu", runtime="fastest")
    assert fastest.encoder.runtime == "torch" and fastest.encoder_ms_per_frame == {}
    assert "only torch outputs" in fastest.runtime_note and fastest.runtime_note in fastest.summary()
    for runtime in ("onnxruntime", "onnxruntime-int8", "torch-compile"):
        with pytest.raises(BundleError, match=rf"runtime '{runtime}' outputs pooled embeddings only.*'fastest'"):
            load_bundle(bc.bundles["cls"], precision="fp32", device="cpu", runtime=runtime)


def copy_cell(cell_json: Path, directory: Path, **changes) -> Path:
    """The run's two files in another results directory, the result JSON with `changes`."""
    target = directory / cell_json.relative_to(cell_json.parents[4])
    target.parent.mkdir(parents=True)
    target.with_suffix(".safetensors").write_bytes(cell_json.with_suffix(".safetensors").read_bytes())
    target.write_text(json.dumps({**json.loads(cell_json.read_text()), **changes}))
    return target


def test_export_refuses_another_encoder_and_a_foreign_policy(bc, tmp_path):
    wrong = copy_cell(bc.cells["cls"], tmp_path / "wrong", encoder_sha256="0" * 64)
    with pytest.raises(BundleError, match=f"its sha256 is {bc.named.sha256}, .*encoder_sha256 is {'0' * 64}"):
        export_bc_bundle(wrong, tmp_path / "out")
    with pytest.raises(BundleError, match=f"'random' is not the one .*encoder_sha256 is {bc.named.sha256}"):
        export_bc_bundle(bc.cells["cls"], tmp_path / "out", encoder_source="random")
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.*"))
    # An encoder that the benchmark loaded from a checkpoint is named by its file stem: it needs the path.
    stem = copy_cell(bc.cells["cls"], tmp_path / "stem", cell={**asdict(Cell("FrankaReach", "mae_tiny", "cls", 0))})
    with pytest.raises(BundleError, match="cannot load encoder 'mae_tiny'.*pass that checkpoint"):
        export_bc_bundle(stem, tmp_path / "out")
    # A policy whose frozen final norm is not the encoder's was trained on another encoder.
    foreign = copy_cell(bc.cells["cls"], tmp_path / "foreign")
    state = load_file(str(foreign.with_suffix(".safetensors")))
    state["final_norm.bias"] += 0.5
    save_file(state, str(foreign.with_suffix(".safetensors")))
    with pytest.raises(BundleError, match="final norm differs from the encoder's"):
        export_bc_bundle(foreign, tmp_path / "out")
    with pytest.raises(FileExistsError):
        export_bc_bundle(bc.cells["cls"], bc.bundles["cls"])


def test_the_encoder_hash_is_of_the_fp32_weights_whatever_the_run_encoded_in(bc):
    """Precision "auto" runs the benchmark's encoder in bf16 where that is native; its recorded hash is still that
    of the fp32 weights, so a run's identity does not depend on the machine it ran on."""
    with warnings.catch_warnings():  # bf16 on a CPU without it natively: slow, but only loaded here
        warnings.simplefilter("ignore", UserWarning)
        named = load_named_encoder("default", precision="bf16")
    assert named.encoder.dtype == torch.bfloat16 and named.sha256 == bc.named.sha256


def test_tampered_bc_bundle_is_refused(bc, tmp_path):
    for name in ("policy.safetensors", "bundle.json"):
        tampered = tmp_path / name
        tampered.mkdir()
        for p in bc.bundles["map"].iterdir():
            (tampered / p.name).write_bytes(p.read_bytes())
        data = bytearray((tampered / name).read_bytes())
        data[-2] ^= 1
        (tampered / name).write_bytes(bytes(data))
        with pytest.raises(BundleError, match=f"{name} does not match its sha256"):
            load_bundle(tampered)


def test_command_line_export_bc_with_a_checkpoint_encoder(bc, tmp_path, capsys):
    checkpoint = tmp_path / "encoders" / "mae_tiny.safetensors"  # the shipped encoder under another name
    checkpoint.parent.mkdir()
    checkpoint.write_bytes((PRETRAINED_DIR / "encoder.safetensors").read_bytes())
    checkpoint.with_suffix(".json").write_bytes((PRETRAINED_DIR / "encoder.json").read_bytes())
    cell = copy_cell(bc.cells["map"], tmp_path / "pvm", cell=asdict(Cell("FrankaReach", "mae_tiny", "map", 0)))
    out = tmp_path / "bundle"
    # The command line's main (python -m learner.deployment.bundle, precontrol-bundle), in this process.
    assert bundle_main(["export-bc", "--cell", str(cell), "--out", str(out)]) == 1
    assert "cannot load encoder 'mae_tiny'" in capsys.readouterr().err and not out.exists()
    assert bundle_main(["export-bc", "--cell", str(cell), "--out", str(out), "--encoder", str(checkpoint)]) == 0
    printed = capsys.readouterr().out
    assert "BC policy (map pooling" in printed and "FrankaReach/mae_tiny/map/seed0" in printed
    meta = json.loads((out / "bundle.json").read_text())
    assert meta["encoder"]["source"] == str(checkpoint) and meta["encoder"]["source_sha256"] == sha256_file(checkpoint)
    bundle, original = (load_bundle(d, precision="fp32", device="cpu") for d in (out, bc.bundles["map"]))
    np.testing.assert_array_equal(bundle.embed(bc.frames[2]), original.embed(bc.frames[2]))


def test_policy_node_drives_the_standin_robot_with_a_bc_bundle(bc):
    """As tests/test_policy_node.py with a PPO bundle: the node starts e-stopped, is armed with the credential,
    then commands at the rate, in the controller's order, within every limit."""
    tmp = bc.tmp
    key_file, key = make_arm_key(tmp)
    standin = start_standin(tmp / "standin.log")
    policy = start_policy_node(
        bc.bundles["map"],
        tmp / "policy.log",
        *NODE_PARAMS,
        f"arm_key_file:={key_file}",
        "trace:=true",
    )
    probe = Probe(trace_topic="/policy/trace")
    log = tmp / "policy.log"
    try:
        assert probe.spin_until(lambda: probe.status.get("state") == "estopped", timeout=120), (
            f"policy node never came up: {probe.status}\n{log.read_text()}"
        )
        assert probe.status["reason"].startswith("not armed") and not probe.commands
        assert probe.status["encoder_runtime"] == "torch"  # the default runtime "fastest", for a BC bundle
        assert "a BC policy pools the tokens, which only torch outputs" in log.read_text()
        armed, why = probe.arm("/policy", key)
        assert armed, why
        assert probe.spin_until(lambda: probe.status.get("state") == "running", timeout=10), probe.status
        assert probe.spin_until(lambda: probe.commands, timeout=5), "running, but no commands arrive"
        start = probe.commands[0][0]
        lower, upper = limits(json.loads((bc.bundles["map"] / "bundle.json").read_text()))
        # Joint 7 (the controller's first) runs into its margin-shrunk lower limit; joint 4 goes up.
        assert probe.spin_until(lambda: probe.commands[-1][1][0] == pytest.approx(lower[0], abs=1e-9), timeout=10), (
            "joint 7 never reached its (margin-shrunk) lower limit"
        )
        probe.spin_for(1.0)
        window = [t for t, _ in probe.commands if t >= start + 0.5]
        rate = (len(window) - 1) / (window[-1] - window[0])
        assert RATE * 0.7 <= rate <= RATE * 1.05, f"{rate:.1f} commands/s, configured {RATE}"
        commands, fractions, rates, changes = probe.motion()
        assert commands.shape[1] == 7 and np.all(np.isfinite(commands))
        assert np.all(commands >= lower - 1e-9) and np.all(commands <= upper + 1e-9)
        assert len(changes) > 0.8 * len(commands), f"{len(changes)} of {len(commands)} commands checked"
        assert min(fractions) >= MIN_PERIOD_FRACTION - 1e-9
        assert_within_motion_limits(rates, changes)
        assert commands[-1, 0] < HOME["panda_joint7"] - 0.3 and commands[-1, 3] > HOME["panda_joint4"] + 0.3
        status = probe.status
        assert status["limit_hits"].get("position", 0) > 0 and status["limit_hits"]["velocity"] > 0
        assert status["counts"]["holds"] == 1, status  # the start, not armed: none while running
        assert status["inference_ms"]["policy"]["p50"] > 0
    finally:
        probe.close()
        codes = stop(policy), stop(standin)
        assert codes == (STOPPED, STOPPED), f"exit codes {codes}\n{log.read_text()}"
        assert "Traceback" not in log.read_text(), log.read_text()
