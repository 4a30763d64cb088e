"""Policy bundles: a trained pixel policy as ONE self-contained, verified directory for running on a robot.

    python -m learner.deployment.bundle export --run runs/RUN --out bundles/reach     # newest checkpoint of the run
    python -m learner.deployment.bundle export-bc --cell runs/pvm/cells/T/E/P/seed0.json --out bundles/bc
    python -m learner.deployment.bundle verify bundles/reach                          # check hashes, print a summary

Two kinds of policy (bundle.json's policy.kind): "actor_critic", a PPO policy of learner.rl (its mean acts; it
reads the encoder's pooled embedding, or with a token pooling pools the patch tokens itself),
and "bc", a behaviour-cloning policy of the pre-trained vision model benchmark (learner.benchmark.pvm), which
pools the encoder's tokens itself (the frozen final norm, then CLS, mean or attentive pooling) and reads the
joint positions where it was trained with proprioception. The node drives a robot with either the same way.

Layout of a bundle directory (nothing else may be in it):
- `manifest.json`: format tag and version, and the sha256 and size of every other file. Loading refuses a
  bundle whose files differ from the manifest in any way (missing, extra, changed).
- `bundle.json`: what the policy expects and what its actions mean: the policy's kind and shape, the encoder's
  architecture and where it came from, the observation layout (joint names and order, the joint limits used
  for scaling, velocity scale), the action semantics (delta joint targets: speed scale per joint, action scale,
  dt), the image preprocessing (camera frame -> encoder input), the training configuration and provenance.
- `policy.safetensors`: the policy's weights. `encoder.safetensors`: the frozen ViT's fp32 weights (a copy, so
  the bundle does not depend on what "default" means in a later checkout).

Nothing is unpickled: tensors are safetensors, everything else JSON. Format version 1 (before policy kinds)
holds an actor-critic and still loads.
"""

import argparse
import hashlib
import json
import shutil
import sys
import tempfile
import warnings
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from learner.benchmark.bc import BCPolicy, PolicyShape
from learner.benchmark.features import encoder_hash
from learner.rl.actor_critic import ActorCritic, ActorCriticSpec
from learner.rl.checkpoint import checkpoint_paths, latest_checkpoint, load_policy, run_settings
from learner.rl.config import TOKEN_POOLINGS
from learner.vision.encoder import FrozenEncoder
from learner.vision.loading import checkpoint_file, config_from_dict, load_vit
from learner.vision.preprocess import IMAGENET_MEAN, IMAGENET_STD, crop_resize_uint8
from learner.vision.runtime_choice import fastest_single_frame_encoder
from learner.vision.vit import POOLS, VisionTransformer

FORMAT = "precontrol-policy-bundle"
FORMAT_VERSION = 2
"""Bumped whenever a field's meaning changes; a loader refuses versions it does not know."""
READABLE_VERSIONS = (1, 2)
"""Version 1: no policy.kind (always an actor-critic). Version 2: policy.kind, one of POLICY_KINDS."""
POLICY_KINDS = ("actor_critic", "bc")
TOKEN_RUNTIMES = ("torch", "fastest")
"""Encoder runtimes of a bundle whose policy pools the tokens itself (BC, and an actor-critic with a token pooling):
only the torch runtime outputs tokens (the ONNX graphs and torch-compile's end at the pooled embedding);
"fastest" therefore means torch for it."""
MANIFEST = "manifest.json"
META = "bundle.json"
POLICY_WEIGHTS = "policy.safetensors"
ENCODER_WEIGHTS = "encoder.safetensors"
BUNDLE_FILES = (META, POLICY_WEIGHTS, ENCODER_WEIGHTS)
SELU_ALPHA, SELU_SCALE = 1.6732632423543772848170429916717, 1.0507009873554804934193349852946  # torch's nn.SELU
VELOCITY_SCALE = 0.1
"""PixMC's proprio: joint velocities enter the observation multiplied by 0.1."""


class BundleError(ValueError):
    """A bundle that must not be used: wrong format or version, a file that fails its hash, a bad layout."""


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def urdf_joint_limits(urdf_path: str | Path, joints: tuple[str, ...]) -> tuple[list[float], list[float]]:
    """(lower, upper) of `joints` from the URDF's <limit> elements: what sim.robot scales proprio with."""
    limits = {j.get("name"): j.find("limit") for j in ET.parse(urdf_path).getroot().iter("joint")}
    found = {name: limit for name, limit in limits.items() if limit is not None}
    missing = [name for name in joints if name not in found]
    if missing:
        raise BundleError(f"{urdf_path} has no <limit> for joints {missing}")
    return ([float(found[n].get("lower", 0.0)) for n in joints], [float(found[n].get("upper", 0.0)) for n in joints])


# ---------------------------------------------------------------------------------------------- export


def task_layout(task: str) -> dict:
    """Observation layout and action semantics of a sim task, for the bundle (imports sim, not pybullet state)."""
    from sim.config import EnvConfig, robot_spec
    from sim.env import ACTION_SCALE, CONTROL_DT

    spec = robot_spec(EnvConfig(task=task).robot_name)
    lower, upper = urdf_joint_limits(spec.urdf_path, spec.joints)
    speed = [spec.arm_speed_scale] * len(spec.arm_joints) + [spec.hand_speed_scale] * len(spec.hand_joints)
    return {
        "robot": spec.name,
        "observation": {
            "joint_names": list(spec.joints),
            "arm_joints": list(spec.arm_joints),
            "lower": lower,
            "upper": upper,
            "velocity_scale": VELOCITY_SCALE,
            "proprio": "concat(2 * (q - lower) / (upper - lower) - 1, velocity_scale * qd), "
            "joints in joint_names order",
        },
        "action": {
            "kind": "delta_joint_target",
            "joint_names": list(spec.joints),
            "speed_scale": speed,
            "action_scale": ACTION_SCALE,
            "dt": CONTROL_DT,
            "clip": 1.0,
            "meaning": "target = clamp(target + speed_scale * dt * action_scale * clip(a, -1, 1), lower, upper)",
        },
    }


def image_preprocessing(image_size: int) -> dict:
    """How a camera frame of any size becomes the encoder's input (what learner.vision.encoder.preprocess does)."""
    from sim.camera import SQUARE_FOV_DEG

    return {
        "color": "rgb",
        "crop": "center_square",
        "size": image_size,
        "resize": "bilinear_antialias",
        "normalize_mean": list(IMAGENET_MEAN),
        "normalize_std": list(IMAGENET_STD),
        "trained_camera_fov_deg": SQUARE_FOV_DEG,
        "steps": "take the centred square of side min(H, W), resize it to size x size, scale to [0, 1], "
        "normalise with mean/std",
    }


def encoder_entry(vit: VisionTransformer, source: str, output: str) -> dict:
    """bundle.json's encoder entry: architecture, source (with its file's sha256 where the source is one file:
    not "random" nor a named external model) and what the policy reads from it (`output`)."""
    source_file = None if source == "random" else checkpoint_file(source)
    return {
        "file": ENCODER_WEIGHTS,
        "vit_config": asdict(vit.config),
        "source": source,
        "source_sha256": sha256_file(source_file) if source_file is not None and source_file.is_file() else None,
        "output": output,
    }


def export_bundle(run_dir: str | Path, out_dir: str | Path, checkpoint: str | Path | None = None) -> Path:
    """Write a bundle of `checkpoint` (default: the run's newest) into `out_dir`, which must not exist or be empty.

    The bundle is written into a temporary sibling and renamed, so a failed export leaves no partial bundle.
    """
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    stem = Path(checkpoint) if checkpoint else latest_checkpoint(run_dir)
    if stem is None:
        raise FileNotFoundError(f"{run_dir} has no checkpoints (looked for {run_dir / 'checkpoints' / 'iter_*.json'})")
    tensor_path, json_path = checkpoint_paths(stem)
    meta = json.loads(json_path.read_text()) if json_path.is_file() else None
    if meta is None:
        raise FileNotFoundError(f"checkpoint config {json_path} does not exist")
    trainer = meta.get("trainer", {})
    try:
        run = run_settings(meta)
    except ValueError as error:
        raise BundleError(f"{json_path}: {error}") from None
    actor_critic = load_policy(stem)
    if actor_critic.spec.obs_kind != "pixels":
        raise BundleError(
            f"{stem} is an {actor_critic.spec.obs_kind!r} policy: it needs simulator state that a "
            "robot does not have; only 'pixels' policies can be bundled"
        )
    vit = load_vit(run.encoder)
    if vit.config.embed_dim != actor_critic.spec.embed_dim:
        raise BundleError(
            f"encoder {run.encoder!r} gives {vit.config.embed_dim}-d embeddings but the "
            f"policy expects {actor_critic.spec.embed_dim}"
        )
    layout = task_layout(run.task)
    if 2 * len(layout["observation"]["joint_names"]) != actor_critic.spec.proprio_dim:
        raise BundleError(
            f"task {run.task} has {len(layout['observation']['joint_names'])} joints but "
            f"the policy's proprio has {actor_critic.spec.proprio_dim} values"
        )
    bundle = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "task": run.task,
        **layout,
        "image": image_preprocessing(vit.config.image_size),
        "policy": {
            "kind": "actor_critic",
            "file": POLICY_WEIGHTS,
            "actor_critic": asdict(actor_critic.spec),
            "deterministic": "policy mean",
        },
        "encoder": encoder_entry(
            vit,
            run.encoder,
            f"the L patch tokens (L, D) before the final norm (the policy holds its own trained copy of the norm, "
            f"then pools them: {actor_critic.spec.pooling})"
            if actor_critic.spec.pooling in TOKEN_POOLINGS
            else POOLS[vit.config.pool] + " before the final norm (the policy holds its own trained copy of the norm)",
        ),
        # The one-process trainer counts iterations, the learner node updates: the same thing.
        "training": {
            "train_config": run.config,
            "ppo_config": meta.get("ppo_config"),
            "iteration": trainer.get("iteration", trainer.get("updates")),
            "global_step": trainer.get("global_step"),
        },
        "provenance": {
            "run_dir": str(run_dir.resolve()),
            "checkpoint": str(Path(stem).resolve()),
            "checkpoint_sha256": sha256_file(tensor_path),
            "exported": datetime.now(UTC).isoformat(timespec="seconds"),
        },
    }
    return write_bundle(out_dir, bundle, actor_critic.state_dict(), vit)


def export_bc_bundle(cell_json: str | Path, out_dir: str | Path, encoder_source: str | None = None) -> Path:
    """Write a bundle of a finished benchmark run (learner.benchmark.pvm.run_cell's cells/<task>/<encoder>/
    <pooling>/seed<k>.json and the BCPolicy state dict beside it, seed<k>.safetensors) into `out_dir`.

    The encoder is loaded from the cell's encoder name ("default", "slotmim", "random", a named external model) or from
    `encoder_source` (a checkpoint path: a checkpoint encoder's table name is only its file stem), and must be
    the one the run trained on: its learner.benchmark.features.encoder_hash must equal the cell's
    encoder_sha256 (of its fp32 weights).
    Written like export_bundle: into a temporary sibling, then renamed."""
    cell_json, out_dir = Path(cell_json), Path(out_dir)
    result = json.loads(cell_json.read_text())
    missing = [k for k in ("cell", "policy_shape", "encoder_sha256") if k not in result]
    if missing:
        raise BundleError(f"{cell_json} is not a benchmark run's result (precontrol-bench-pvm): it has no {missing}")
    cell, weights_path = result["cell"], cell_json.with_suffix(".safetensors")
    if not weights_path.is_file():
        raise FileNotFoundError(f"{cell_json}'s policy {weights_path} does not exist")
    shape_fields = result["policy_shape"]
    shape = PolicyShape(**{**shape_fields, "hidden_sizes": tuple(shape_fields["hidden_sizes"])})
    if shape.history != 1:
        raise BundleError(
            f"{cell_json}'s policy fuses {shape.history} frames; the policy node acts on one frame at a time"
        )
    source = encoder_source or cell["encoder"]
    try:
        vit = load_vit(source)
    except (ValueError, FileNotFoundError, OSError) as error:
        raise BundleError(
            f"cannot load encoder {source!r} for {cell_json} (its encoder {cell['encoder']!r}): {error}; an encoder "
            "that the benchmark loaded from a checkpoint is named by its file stem: pass that checkpoint "
            "(encoder_source, --encoder PATH)"
        ) from None
    check_encoder_hash(vit, result["encoder_sha256"], source)
    policy = BCPolicy(shape)
    try:
        policy.load_state_dict(load_file(str(weights_path)))
    except RuntimeError as error:
        raise BundleError(f"{weights_path} does not hold a BC policy of shape {shape}: {error}") from None
    layout = task_layout(cell["task"])
    check_bc_policy(shape, policy, vit, len(layout["observation"]["joint_names"]))
    layout["observation"]["proprio"] = (
        "q: joint positions (radians, metres for prismatic joints), unscaled, joints in joint_names order, as "
        "the benchmark's closed-loop evaluation reads them (obs.joint_position); velocities unused"
        if shape.proprio_dim
        else "none: the policy reads the image only"
    )
    bundle = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "task": cell["task"],
        **layout,
        "image": image_preprocessing(vit.config.image_size),
        "policy": {
            "kind": "bc",
            "file": POLICY_WEIGHTS,
            "bc_policy": asdict(shape),
            "deterministic": "the MLP's output",
            "forward": "mlp(concat(pooling(final_norm(tokens)), q if proprio_dim else nothing))",
        },
        "encoder": {
            **encoder_entry(
                vit,
                source,
                "all tokens (1 + L, D), CLS first, before the final norm (the policy holds the "
                "encoder's final norm, frozen, then pools)",
            ),
            "sha256": result["encoder_sha256"],
        },
        "training": {
            "kind": "bc",
            "cell": cell,
            "protocol": result.get("protocol"),
            "demonstrations": result.get("demonstrations"),
            "best_step": result.get("best_step"),
            "best_success": result.get("best_success"),
            "best_ci95": result.get("best_ci95"),
        },
        "provenance": {
            "cell_json": str(cell_json.resolve()),
            "cell_json_sha256": sha256_file(cell_json),
            "policy_sha256": sha256_file(weights_path),
            "exported": datetime.now(UTC).isoformat(timespec="seconds"),
        },
    }
    return write_bundle(out_dir, bundle, policy.state_dict(), vit)


def check_encoder_hash(vit: VisionTransformer, expected_sha256: str, source: str) -> None:
    """A BundleError naming both hashes unless `vit` is the encoder a benchmark run recorded
    (learner.benchmark.features.encoder_hash: of the fp32 weights, whatever precision the run encoded in)."""
    actual = encoder_hash(vit)
    if actual != expected_sha256:
        raise BundleError(
            f"encoder {source!r} is not the one the benchmark run trained on: its sha256 is {actual}, "
            f"the run's encoder_sha256 is {expected_sha256}"
        )


def check_bc_policy(shape: PolicyShape, policy: BCPolicy, vit: VisionTransformer, joints: int) -> None:
    """A BC policy fits the encoder and the task: its width, its frozen final norm (the encoder's own), one
    action per joint and no proprioception or every joint's position."""
    if shape.embed_dim != vit.config.embed_dim:
        raise BundleError(f"the BC policy reads {shape.embed_dim}-d tokens, the encoder gives {vit.config.embed_dim}")
    norm = {k: v.float() for k, v in vit.norm.state_dict().items()}
    if any(not torch.equal(v, norm[k]) for k, v in policy.final_norm.state_dict().items()):
        raise BundleError("the BC policy's frozen final norm differs from the encoder's: trained on another encoder")
    if shape.action_dim != joints:
        raise BundleError(f"the task has {joints} joints but the BC policy gives {shape.action_dim} actions")
    if shape.proprio_dim not in (0, joints):
        raise BundleError(
            f"the BC policy reads {shape.proprio_dim} proprioceptive values; valid: 0 (none) or {joints} (the "
            "joint positions)"
        )


def write_bundle(out_dir: Path, bundle: dict, policy_state: dict[str, torch.Tensor], vit: VisionTransformer) -> Path:
    """bundle.json, the policy's and the encoder's (fp32) weights and the manifest, into a temporary sibling of
    `out_dir` (which must not exist or be empty), then renamed to it: a failed export leaves no partial bundle."""
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir} exists and is not empty; choose a new directory")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        save_file({k: v.detach().contiguous() for k, v in policy_state.items()}, str(staging / POLICY_WEIGHTS))
        save_file(
            {k: v.detach().float().contiguous() for k, v in vit.state_dict().items()}, str(staging / ENCODER_WEIGHTS)
        )
        (staging / META).write_text(json.dumps(bundle, indent=2))
        files = {
            name: {"sha256": sha256_file(staging / name), "bytes": (staging / name).stat().st_size}
            for name in BUNDLE_FILES
        }
        (staging / MANIFEST).write_text(
            json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION, "files": files}, indent=2)
        )
        if out_dir.exists():
            out_dir.rmdir()
        staging.rename(out_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out_dir


# ------------------------------------------------------------------------------------------------ load


def verify_bundle(bundle_dir: str | Path) -> dict:
    """Check the manifest against the directory; returns bundle.json's content. Raises BundleError saying what
    is wrong (unknown format or version, missing / extra / altered file)."""
    bundle_dir = Path(bundle_dir)
    manifest_path = bundle_dir / MANIFEST
    if not manifest_path.is_file():
        raise BundleError(f"{bundle_dir} is not a policy bundle: it has no {MANIFEST}")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as e:
        raise BundleError(f"{manifest_path} is not valid JSON: {e}") from e
    if manifest.get("format") != FORMAT:
        raise BundleError(f"{manifest_path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    if manifest.get("format_version") not in READABLE_VERSIONS:
        raise BundleError(
            f"{bundle_dir}: bundle format version {manifest.get('format_version')!r}; this precontrol "
            f"reads versions {list(READABLE_VERSIONS)} (re-export the bundle with this version)"
        )
    listed = manifest.get("files", {})
    present = {p.name for p in bundle_dir.iterdir()} - {MANIFEST}
    problems = [f"missing {name}" for name in sorted(set(listed) - present)]
    problems += [f"unlisted file {name}" for name in sorted(present - set(listed))]
    for name in sorted(set(listed) & present):
        if sha256_file(bundle_dir / name) != listed[name]["sha256"]:
            problems.append(f"{name} does not match its sha256 in the manifest (altered or corrupted)")
    if set(BUNDLE_FILES) - set(listed):
        problems.append(f"manifest lists no {sorted(set(BUNDLE_FILES) - set(listed))}")
    if problems:
        raise BundleError(f"refusing policy bundle {bundle_dir}: " + "; ".join(problems))
    return json.loads((bundle_dir / META).read_text())


@dataclass(frozen=True)
class ObservationLayout:
    """How joint readings become the policy's proprio (PixMC's scaling), in `joint_names` order."""

    joint_names: tuple[str, ...]
    lower: np.ndarray
    """(J,) joint limits used for scaling (from the URDF the policy was trained on)."""
    upper: np.ndarray
    velocity_scale: float

    def proprio(self, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """position, velocity (J,) in joint_names order -> (2J,) float32."""
        scaled = 2.0 * (position - self.lower) / (self.upper - self.lower) - 1.0
        return np.concatenate([scaled, self.velocity_scale * velocity]).astype(np.float32)


@dataclass(frozen=True)
class ActionSemantics:
    """What an action means: a change of the joint position targets (PixMC), in `joint_names` order."""

    joint_names: tuple[str, ...]
    speed_scale: np.ndarray
    """(J,) per joint (PixMC: 1 for the arm, 0.1 for fingers)."""
    action_scale: float
    dt: float
    """The control period the policy was trained at (seconds)."""

    def delta(self, action: np.ndarray, period: float | None = None) -> np.ndarray:
        """action (J,) -> target change (J,) in radians (metres for prismatic joints), before any safety limit.

        In simulation each dt-long step moves the target by speed_scale * action_scale * a * dt: a target velocity
        held for one step. `period` (default dt) is the real command period, so that a node commanding at another
        rate keeps that velocity meaning rather than the per-step one."""
        period = self.dt if period is None else period
        return self.speed_scale * period * self.action_scale * np.clip(action, -1.0, 1.0)


class NumpyActor:
    """The policy mean of a "pixels" ActorCritic in numpy, float64: the robot-side forward for one observation,
    where torch's per-op dispatch costs more than the arithmetic of so small a network (one observation every
    camera frame, as in the policy node: measured in docs/results/node-overheads.md). tests/test_bundle*.py hold
    the two equal."""

    def __init__(self, actor_critic: ActorCritic):
        if actor_critic.spec.obs_kind != "pixels":
            raise ValueError("NumpyActor mirrors the pixels actor (embedding + proprio) only")
        if actor_critic.spec.pooling != "embedding":
            raise ValueError("NumpyActor mirrors a pixels actor that reads the pooled embedding, not tokens")
        modules = list(actor_critic.actor)
        expected = [torch.nn.Linear, torch.nn.SELU] * (len(modules) // 2) + [torch.nn.Linear]
        if [type(m) for m in modules] != expected:
            raise ValueError(f"NumpyActor expects Linear/SELU layers, got {[type(m).__name__ for m in modules]}")

        def arrays(module):  # (weight, bias) as float64 arrays
            return module.weight.detach().double().numpy(), module.bias.detach().double().numpy()

        self.norm_eps = actor_critic.embedding_norm.eps
        self.norm_weight, self.norm_bias = arrays(actor_critic.embedding_norm)
        self.embedding_projection = arrays(actor_critic.embedding_projection)
        self.proprio_projection = arrays(actor_critic.proprio_projection)
        self.layers = [arrays(m) for m in modules[::2]]

    def __call__(self, embedding: np.ndarray, proprio: np.ndarray) -> np.ndarray:
        """embedding (D,), proprio (P,) -> (A,) action mean."""
        x = (embedding - embedding.mean()) / np.sqrt(embedding.var() + self.norm_eps)
        x = x * self.norm_weight + self.norm_bias
        (we, be), (wp, bp) = self.embedding_projection, self.proprio_projection
        h = np.concatenate([we @ x + be, wp @ proprio + bp])
        for k, (w, b) in enumerate(self.layers):
            h = w @ h + b
            if k < len(self.layers) - 1:
                h = SELU_SCALE * np.where(h > 0, h, SELU_ALPHA * np.expm1(np.minimum(h, 0.0)))
        return h


class ActorCriticHead:
    """A PPO actor-critic's policy mean: it reads the encoder's pooled embedding (any runtime), or with a token
    pooling the patch tokens (torch runtime), and the scaled proprio (ObservationLayout.proprio: positions and
    velocities)."""

    kind = "actor_critic"

    def __init__(self, actor_critic: ActorCritic, observation: ObservationLayout):
        self.actor_critic, self.observation = actor_critic.eval(), observation
        self.reads_tokens = actor_critic.spec.pooling in TOKEN_POOLINGS
        """Whether the policy pools the patch tokens itself (then its encoder runs on torch: TOKEN_RUNTIMES)."""
        self._actor = None if self.reads_tokens else NumpyActor(actor_critic)

    @property
    def embed_dim(self) -> int:
        return self.actor_critic.spec.embed_dim

    def features(self, encoder: FrozenEncoder, pixels: np.ndarray) -> np.ndarray:
        """pixels (1, S, S, 3) uint8 -> float32: the encoder's embedding (D,), or for a token pooling the policy's
        projected pooling of the patch tokens (128,) (ActorCritic.image_features)."""
        if not self.reads_tokens:
            return encoder.encode(pixels)[0]
        tokens = torch.from_numpy(encoder.encode_tokens(pixels)[:, 1:])
        with torch.inference_mode():
            return self.actor_critic.image_features({"tokens": tokens})[0].numpy()

    def act(self, embedding: np.ndarray, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        proprio = self.observation.proprio(position, velocity)
        if self._actor is not None:
            return self._actor(np.asarray(embedding, np.float64), proprio)
        with torch.inference_mode():
            image = torch.from_numpy(np.asarray(embedding, np.float32))[None]
            action = self.actor_critic.act_on_image_features(image, torch.from_numpy(proprio).float()[None])
        return action[0].double().numpy()

    def describe(self, meta: dict) -> str:
        return f"policy {self.actor_critic.spec.hidden_sizes}, trained {meta['training']['global_step']} steps"


class BCHead:
    """A benchmark's BC policy: it reads all the encoder's tokens (torch runtime), applies its frozen final norm
    and pooling (BCPolicy.features), and its MLP maps that and, where it was trained with proprioception, the
    joint positions (radians, unscaled, as the benchmark's closed-loop evaluation gives them) to an action."""

    kind = "bc"
    reads_tokens = True

    def __init__(self, policy: BCPolicy):
        self.policy = policy.eval()

    @property
    def embed_dim(self) -> int:
        return self.policy.shape.embed_dim

    def features(self, encoder: FrozenEncoder, pixels: np.ndarray) -> np.ndarray:
        """pixels (1, S, S, 3) uint8 -> (D,) float32: the pooled, normed tokens the MLP reads."""
        tokens = torch.from_numpy(encoder.encode_tokens(pixels))
        with torch.inference_mode():
            return self.policy.features(tokens)[0].numpy()

    def act(self, embedding: np.ndarray, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        features = torch.from_numpy(np.asarray(embedding, np.float32))[None]
        proprio = torch.from_numpy(np.asarray(position, np.float32))[None] if self.policy.shape.proprio_dim else None
        with torch.inference_mode():
            return self.policy.head(features, proprio)[0].double().numpy()

    def describe(self, meta: dict) -> str:
        shape, training = self.policy.shape, meta["training"]
        cell = training["cell"]
        return (
            f"BC policy ({shape.pooling} pooling, MLP {list(shape.hidden_sizes)}, "
            f"{'image and joint positions' if shape.proprio_dim else 'image only'}) of benchmark run "
            f"{cell['task']}/{cell['encoder']}/{cell['pooling']}/seed{cell['seed']}, best success "
            f"{training['best_success']} at step {training['best_step']}"
        )


PolicyHead = ActorCriticHead | BCHead
M = TypeVar("M", bound=torch.nn.Module)


class PolicyBundle:
    """A loaded bundle: the frozen encoder, the policy (head) and the semantics around them."""

    def __init__(
        self,
        bundle_dir: Path,
        meta: dict,
        head: PolicyHead,
        encoder: FrozenEncoder,
        encoder_ms_per_frame: dict[str, float] | None = None,
        runtime_note: str = "",
    ):
        self.dir, self.meta = bundle_dir, meta
        self.head, self.encoder = head, encoder
        self.encoder_ms_per_frame = encoder_ms_per_frame or {}
        """What load_bundle(runtime="fastest") measured: {runtime: median ms per frame}."""
        self.runtime_note = runtime_note
        """Why the encoder runs on another runtime than the one asked for ("" where it does not)."""
        self.observation = observation_layout(meta)
        act = meta["action"]
        self.action = ActionSemantics(
            tuple(act["joint_names"]),
            np.array(act["speed_scale"], np.float64),
            float(act["action_scale"]),
            float(act["dt"]),
        )

    @property
    def kind(self) -> str:
        """The policy's kind, one of POLICY_KINDS."""
        return self.head.kind

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.observation.joint_names

    def encoder_input(self, image: np.ndarray, bgr: bool = False) -> np.ndarray:
        """One camera frame (H, W, 3) uint8 of any size, RGB (or BGR with bgr=True) -> (1, S, S, 3) uint8 RGB at
        the encoder's size S: the centred square, resized as uint8 (learner.vision.encoder.crop_resize_uint8).

        Channels are swapped only after the resize, on S x S pixels instead of the camera's."""
        with warnings.catch_warnings():  # a read-only view of the message's buffer: only ever read
            warnings.simplefilter("ignore", UserWarning)
            pixels = crop_resize_uint8(image[None], self.encoder.image_size).permute(0, 2, 3, 1).numpy()
        return np.ascontiguousarray(pixels[..., ::-1] if bgr else pixels)

    def embed(self, image: np.ndarray, bgr: bool = False) -> np.ndarray:
        """One camera frame (H, W, 3) uint8 (RGB, or BGR with bgr=True) of any size -> (D,) float32: what the
        policy reads of it (an actor-critic: the encoder's embedding; BC: its pooled tokens)."""
        return self.head.features(self.encoder, self.encoder_input(image, bgr))

    def act(self, embedding: np.ndarray, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Deterministic action (A,) float64 from an embed() output (D,) and the joints' positions and velocities
        (J,), in joint_names order."""
        return self.head.act(embedding, position, velocity)

    def summary(self) -> str:
        vit = self.encoder.config
        return (
            f"bundle {self.dir}: task {self.meta['task']}, {len(self.joint_names)} joints, "
            f"encoder {self.meta['encoder']['source']} ({vit.embed_dim}-d, {vit.image_size}px, patch "
            f"{vit.patch_size}), {self.head.describe(self.meta)}, dt {self.action.dt:.4f} s"
            + (f"; {self.runtime_note}" if self.runtime_note else "")
        )


def observation_layout(meta: dict) -> ObservationLayout:
    obs = meta["observation"]
    return ObservationLayout(
        tuple(obs["joint_names"]),
        np.array(obs["lower"], np.float64),
        np.array(obs["upper"], np.float64),
        float(obs["velocity_scale"]),
    )


def policy_kind(meta: dict) -> str:
    """bundle.json's policy kind; a version-1 bundle names none and holds an actor-critic."""
    kind = meta["policy"].get("kind", "actor_critic" if meta.get("format_version") == 1 else None)
    if kind not in POLICY_KINDS:
        raise BundleError(f"unknown policy kind {kind!r}; known: {list(POLICY_KINDS)}")
    return kind


def load_head(bundle_dir: Path, meta: dict) -> PolicyHead:
    """The bundle's policy, as its kind says, with its weights."""
    joints = len(meta["observation"]["joint_names"])
    if policy_kind(meta) == "bc":
        fields = meta["policy"]["bc_policy"]
        shape = PolicyShape(**{**fields, "hidden_sizes": tuple(fields["hidden_sizes"])})
        if shape.action_dim != joints or shape.proprio_dim not in (0, joints):
            raise BundleError(
                f"BC policy with {shape.action_dim} actions and {shape.proprio_dim} proprioceptive values for "
                f"{joints} joints (valid: {joints} actions, 0 or {joints} values)"
            )
        return BCHead(load_weights(BCPolicy(shape), bundle_dir))
    fields = meta["policy"]["actor_critic"]
    actor_critic = ActorCritic(ActorCriticSpec(**{**fields, "hidden_sizes": tuple(fields["hidden_sizes"])}))
    return ActorCriticHead(load_weights(actor_critic, bundle_dir), observation_layout(meta))


def load_weights(policy: M, bundle_dir: Path) -> M:
    """policy with the bundle's policy.safetensors loaded into it."""
    try:
        policy.load_state_dict(load_file(str(bundle_dir / POLICY_WEIGHTS)))
    except RuntimeError as error:  # a bundle written wrongly, its hashes intact
        raise BundleError(f"{bundle_dir / POLICY_WEIGHTS} does not fit bundle.json's policy: {error}") from None
    return policy


def _check_layout(meta: dict) -> None:
    obs, act = meta["observation"], meta["action"]
    n = len(obs["joint_names"])
    sizes = {
        "observation.lower": len(obs["lower"]),
        "observation.upper": len(obs["upper"]),
        "action.joint_names": len(act["joint_names"]),
        "action.speed_scale": len(act["speed_scale"]),
    }
    wrong = [f"{k} has {v}" for k, v in sizes.items() if v != n]
    if wrong:
        raise BundleError(f"bundle layout is inconsistent: {n} joints but " + ", ".join(wrong))
    if act["kind"] != "delta_joint_target":
        raise BundleError(f"unknown action kind {act['kind']!r}")
    if any(u <= lo for lo, u in zip(obs["lower"], obs["upper"], strict=True)):
        raise BundleError("bundle joint limits have upper <= lower")


def load_bundle(
    bundle_dir: str | Path, precision: str = "auto", device: str | None = None, runtime: str = "torch", threads: int = 1
) -> PolicyBundle:
    """Verify and load a bundle (no network, no pickle). precision, device, runtime, threads: as
    learner.vision.encoder.FrozenEncoder, and runtime "fastest": the faster for one frame at a time, by measurement
    (learner.vision.encoder.fastest_single_frame_encoder; its figures in bundle.encoder_ms_per_frame). A BC
    bundle, and an actor-critic with a token pooling, run the encoder on torch (TOKEN_RUNTIMES): "fastest" then
    loads torch, saying why in bundle.runtime_note (and the summary), and another runtime is refused."""
    bundle_dir = Path(bundle_dir)
    meta = verify_bundle(bundle_dir)
    _check_layout(meta)
    head = load_head(bundle_dir, meta)
    note = ""
    if head.reads_tokens:
        policy = (
            "a BC policy" if isinstance(head, BCHead) else f"a {head.actor_critic.spec.pooling}-pooling actor-critic"
        )
        if runtime not in TOKEN_RUNTIMES:
            raise BundleError(
                f"encoder runtime {runtime!r} outputs pooled embeddings only, and {policy} ({bundle_dir}) "
                f"pools the tokens itself: use one of {list(TOKEN_RUNTIMES)}"
            )
        if runtime == "fastest":
            runtime, note = "torch", f"encoder runtime torch: {policy} pools the tokens, which only torch outputs"

    def make_vit():
        return load_vit(bundle_dir / ENCODER_WEIGHTS, config=config_from_dict(meta["encoder"]["vit_config"]))

    timings: dict[str, float] = {}
    if runtime == "fastest":
        encoder, timings = fastest_single_frame_encoder(make_vit, precision, device, threads)
    else:
        encoder = FrozenEncoder(make_vit(), precision=precision, device=device, runtime=runtime, threads=threads)
    if head.embed_dim != encoder.embed_dim:
        raise BundleError(f"policy expects {head.embed_dim}-d embeddings, encoder gives {encoder.embed_dim}")
    return PolicyBundle(bundle_dir, meta, head, encoder, timings, note)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m learner.deployment.bundle", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    export = commands.add_parser("export", help="write a bundle from a training run's checkpoint")
    export.add_argument(
        "--run", required=True, help="run directory of learner.rl.train or of the graph (deploy.supervisor)"
    )
    export.add_argument("--out", required=True, help="new bundle directory")
    export.add_argument("--checkpoint", default="", help="checkpoint stem; default: the run's newest")
    export_bc = commands.add_parser(
        "export-bc", help="write a bundle from a finished run of the pre-trained vision model benchmark"
    )
    export_bc.add_argument(
        "--cell", required=True, help="the run's result, <bench out>/cells/<task>/<encoder>/<pooling>/seed<k>.json"
    )
    export_bc.add_argument("--out", required=True, help="new bundle directory")
    export_bc.add_argument(
        "--encoder",
        default="",
        help="the encoder's checkpoint; default: the cell's encoder name (default, random, ...)",
    )
    verify = commands.add_parser("verify", help="verify a bundle's hashes and print its summary")
    verify.add_argument("bundle")
    args = parser.parse_args(argv)
    try:
        if args.command in ("export", "export-bc"):
            out = (
                export_bundle(args.run, args.out, args.checkpoint or None)
                if args.command == "export"
                else export_bc_bundle(args.cell, args.out, args.encoder or None)
            )
            print(load_bundle(out, precision="fp32", device="cpu").summary())
        else:
            print(load_bundle(args.bundle, precision="fp32", device="cpu").summary())
    except (BundleError, FileNotFoundError, FileExistsError) as error:
        print(f"precontrol bundle: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
