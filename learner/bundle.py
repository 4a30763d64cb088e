"""Policy bundles: a trained pixel policy as ONE self-contained, verified directory for running on a robot.

    python -m learner.bundle export --run runs/RUN --out bundles/reach     # newest checkpoint of the run
    python -m learner.bundle verify bundles/reach                          # check hashes, print a summary

Layout of a bundle directory (nothing else may be in it):
- `manifest.json`: format tag and version, and the sha256 and size of every other file. Loading refuses a
  bundle whose files differ from the manifest in any way (missing, extra, changed).
- `bundle.json`: what the policy expects and what its actions mean: the ActorCriticSpec, the encoder's
  architecture and where it came from, the observation layout (joint names and order, the joint limits used
  for scaling, velocity scale), the action semantics (delta joint targets: speed scale per joint, action scale,
  dt), the image preprocessing (camera frame -> encoder input), the training configuration and provenance.
- `policy.safetensors`: the actor-critic's weights. `encoder.safetensors`: the frozen ViT's fp32 weights (a
  copy, so the bundle does not depend on what "default" means in a later checkout).

Nothing is unpickled: tensors are safetensors, everything else JSON.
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
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from learner.actor_critic import ActorCritic, ActorCriticSpec
from learner.checkpoint import checkpoint_paths, load_policy, run_settings
from learner.encoder import (IMAGENET_MEAN, IMAGENET_STD, FrozenEncoder, config_from_dict, crop_resize_uint8,
                             fastest_single_frame_encoder, load_vit)
from learner.vit import POOLS

FORMAT = "precontrol-policy-bundle"
FORMAT_VERSION = 1
"""Bumped whenever a field's meaning changes; a loader refuses versions it does not know."""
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
    found = {j.get("name"): j.find("limit") for j in ET.parse(urdf_path).getroot().iter("joint")}
    missing = [name for name in joints if found.get(name) is None]
    if missing:
        raise BundleError(f"{urdf_path} has no <limit> for joints {missing}")
    return ([float(found[n].get("lower", 0.0)) for n in joints], [float(found[n].get("upper", 0.0)) for n in joints])


# ---------------------------------------------------------------------------------------------- export


def latest_checkpoint(run_dir: Path) -> Path:
    """The stem of the run's highest-numbered checkpoint (run/checkpoints/iter_NNNNNN)."""
    stems = sorted(p.with_suffix("") for p in (run_dir / "checkpoints").glob("iter_*.json"))
    if not stems:
        raise FileNotFoundError(f"{run_dir} has no checkpoints (looked for {run_dir / 'checkpoints' / 'iter_*.json'})")
    return stems[-1]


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
            "proprio": "concat(2 * (q - lower) / (upper - lower) - 1, velocity_scale * qd), joints in joint_names order",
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
    """How a camera frame of any size becomes the encoder's input (what learner.encoder.preprocess does)."""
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


def export_bundle(run_dir: str | Path, out_dir: str | Path, checkpoint: str | Path | None = None) -> Path:
    """Write a bundle of `checkpoint` (default: the run's newest) into `out_dir`, which must not exist or be empty.

    The bundle is written into a temporary sibling and renamed, so a failed export leaves no partial bundle.
    """
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    stem = Path(checkpoint) if checkpoint else latest_checkpoint(run_dir)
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
        raise BundleError(f"{stem} is an {actor_critic.spec.obs_kind!r} policy: it needs simulator state that a "
                          "robot does not have; only 'pixels' policies can be bundled")
    vit = load_vit(run.encoder)
    if vit.config.embed_dim != actor_critic.spec.embed_dim:
        raise BundleError(f"encoder {run.encoder!r} gives {vit.config.embed_dim}-d embeddings but the "
                          f"policy expects {actor_critic.spec.embed_dim}")
    layout = task_layout(run.task)
    if 2 * len(layout["observation"]["joint_names"]) != actor_critic.spec.proprio_dim:
        raise BundleError(f"task {run.task} has {len(layout['observation']['joint_names'])} joints but "
                          f"the policy's proprio has {actor_critic.spec.proprio_dim} values")
    encoder_source = run.encoder
    encoder_file = None if encoder_source == "random" else (
        Path(__file__).parent / "pretrained" / "encoder.safetensors" if encoder_source == "default"
        else Path(encoder_source))
    bundle = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "task": run.task,
        **layout,
        "image": image_preprocessing(vit.config.image_size),
        "policy": {"file": POLICY_WEIGHTS, "actor_critic": asdict(actor_critic.spec), "deterministic": "policy mean"},
        "encoder": {"file": ENCODER_WEIGHTS, "vit_config": asdict(vit.config), "source": encoder_source,
                    "source_sha256": sha256_file(encoder_file) if encoder_file else None,
                    "output": POOLS[vit.config.pool]
                    + " before the final norm (the policy holds its own trained copy of the norm)"},
        # The one-process trainer counts iterations, the learner node updates: the same thing.
        "training": {"train_config": run.config, "ppo_config": meta.get("ppo_config"),
                     "iteration": trainer.get("iteration", trainer.get("updates")),
                     "global_step": trainer.get("global_step")},
        "provenance": {"run_dir": str(run_dir.resolve()), "checkpoint": str(Path(stem).resolve()),
                       "checkpoint_sha256": sha256_file(tensor_path),
                       "exported": datetime.now(timezone.utc).isoformat(timespec="seconds")},
    }
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir} exists and is not empty; choose a new directory")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        save_file({k: v.detach().contiguous() for k, v in actor_critic.state_dict().items()},
                  str(staging / POLICY_WEIGHTS))
        save_file({k: v.detach().float().contiguous() for k, v in vit.state_dict().items()},
                  str(staging / ENCODER_WEIGHTS))
        (staging / META).write_text(json.dumps(bundle, indent=2))
        files = {name: {"sha256": sha256_file(staging / name), "bytes": (staging / name).stat().st_size}
                 for name in BUNDLE_FILES}
        (staging / MANIFEST).write_text(json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION,
                                                    "files": files}, indent=2))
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
    if manifest.get("format_version") != FORMAT_VERSION:
        raise BundleError(f"{bundle_dir}: bundle format version {manifest.get('format_version')!r}; this precontrol "
                          f"reads version {FORMAT_VERSION} only (re-export the bundle with this version)")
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
    where torch's per-op dispatch costs more than the arithmetic of so small a network (one observation 33 ms
    after the last, as in the policy node: torch 1.4 ms, numpy 0.8 ms here). tests/test_bundle*.py hold the
    two equal."""

    def __init__(self, actor_critic: ActorCritic):
        if actor_critic.spec.obs_kind != "pixels":
            raise ValueError("NumpyActor mirrors the pixels actor (embedding + proprio) only")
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


class PolicyBundle:
    """A loaded bundle: the frozen encoder, the actor-critic and the semantics around them."""

    def __init__(self, bundle_dir: Path, meta: dict, actor_critic: ActorCritic, encoder: FrozenEncoder,
                 encoder_ms_per_frame: dict[str, float] | None = None):
        self.dir, self.meta = bundle_dir, meta
        self.actor_critic, self.encoder = actor_critic, encoder
        self._actor = NumpyActor(actor_critic)
        self.encoder_ms_per_frame = encoder_ms_per_frame or {}
        """What load_bundle(runtime="fastest") measured: {runtime: median ms per frame}."""
        obs, act = meta["observation"], meta["action"]
        self.observation = ObservationLayout(tuple(obs["joint_names"]), np.array(obs["lower"], np.float64),
                                             np.array(obs["upper"], np.float64), float(obs["velocity_scale"]))
        self.action = ActionSemantics(tuple(act["joint_names"]), np.array(act["speed_scale"], np.float64),
                                      float(act["action_scale"]), float(act["dt"]))

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.observation.joint_names

    def encoder_input(self, image: np.ndarray, bgr: bool = False) -> np.ndarray:
        """One camera frame (H, W, 3) uint8 of any size, RGB (or BGR with bgr=True) -> (1, S, S, 3) uint8 RGB at
        the encoder's size S: the centred square, resized as uint8 (learner.encoder.crop_resize_uint8).

        Channels are swapped only after the resize, on S x S pixels instead of the camera's."""
        with warnings.catch_warnings():  # a read-only view of the message's buffer: only ever read
            warnings.simplefilter("ignore", UserWarning)
            pixels = crop_resize_uint8(image[None], self.encoder.image_size).permute(0, 2, 3, 1).numpy()
        return np.ascontiguousarray(pixels[..., ::-1] if bgr else pixels)

    def embed(self, image: np.ndarray, bgr: bool = False) -> np.ndarray:
        """One camera frame (H, W, 3) uint8 (RGB, or BGR with bgr=True) of any size -> (D,) float32 embedding."""
        return self.encoder.encode(self.encoder_input(image, bgr))[0]

    def act(self, embedding: np.ndarray, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        """Deterministic action (the policy mean), (A,) float64, from an embedding (D,) and joints (J,)."""
        return self._actor(np.asarray(embedding, np.float64), self.observation.proprio(position, velocity))

    def summary(self) -> str:
        spec, vit = self.actor_critic.spec, self.encoder.config
        return (f"bundle {self.dir}: task {self.meta['task']}, {len(self.joint_names)} joints, "
                f"encoder {self.meta['encoder']['source']} ({vit.embed_dim}-d, {vit.image_size}px, patch "
                f"{vit.patch_size}), policy {spec.hidden_sizes}, dt {self.action.dt:.4f} s, "
                f"trained {self.meta['training']['global_step']} steps")


def _check_layout(meta: dict) -> None:
    obs, act = meta["observation"], meta["action"]
    n = len(obs["joint_names"])
    sizes = {"observation.lower": len(obs["lower"]), "observation.upper": len(obs["upper"]),
             "action.joint_names": len(act["joint_names"]), "action.speed_scale": len(act["speed_scale"])}
    wrong = [f"{k} has {v}" for k, v in sizes.items() if v != n]
    if wrong:
        raise BundleError(f"bundle layout is inconsistent: {n} joints but " + ", ".join(wrong))
    if act["kind"] != "delta_joint_target":
        raise BundleError(f"unknown action kind {act['kind']!r}")
    if any(u <= lo for lo, u in zip(obs["lower"], obs["upper"])):
        raise BundleError("bundle joint limits have upper <= lower")


def load_bundle(bundle_dir: str | Path, precision: str = "auto", device: str | None = None,
                runtime: str = "torch", threads: int = 1) -> PolicyBundle:
    """Verify and load a bundle (no network, no pickle). precision, device, runtime, threads: as
    learner.encoder.FrozenEncoder, and runtime "fastest": the faster for one frame at a time, by measurement
    (learner.encoder.fastest_single_frame_encoder; its figures in bundle.encoder_ms_per_frame)."""
    bundle_dir = Path(bundle_dir)
    meta = verify_bundle(bundle_dir)
    _check_layout(meta)
    fields = meta["policy"]["actor_critic"]
    actor_critic = ActorCritic(ActorCriticSpec(**{**fields, "hidden_sizes": tuple(fields["hidden_sizes"])}))
    actor_critic.load_state_dict(load_file(str(bundle_dir / POLICY_WEIGHTS)))
    def make_vit():
        return load_vit(bundle_dir / ENCODER_WEIGHTS, config=config_from_dict(meta["encoder"]["vit_config"]))

    timings = {}
    if runtime == "fastest":
        encoder, timings = fastest_single_frame_encoder(make_vit, precision, device, threads)
    else:
        encoder = FrozenEncoder(make_vit(), precision=precision, device=device, runtime=runtime, threads=threads)
    if actor_critic.spec.embed_dim != encoder.embed_dim:
        raise BundleError(f"policy expects {actor_critic.spec.embed_dim}-d embeddings, encoder gives {encoder.embed_dim}")
    return PolicyBundle(bundle_dir, meta, actor_critic.eval(), encoder, timings)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m learner.bundle", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    export = commands.add_parser("export", help="write a bundle from a training run's checkpoint")
    export.add_argument("--run", required=True,
                        help="run directory of learner.train or of the graph (deploy.supervisor)")
    export.add_argument("--out", required=True, help="new bundle directory")
    export.add_argument("--checkpoint", default="", help="checkpoint stem; default: the run's newest")
    verify = commands.add_parser("verify", help="verify a bundle's hashes and print its summary")
    verify.add_argument("bundle")
    args = parser.parse_args(argv)
    try:
        if args.command == "export":
            out = export_bundle(args.run, args.out, args.checkpoint or None)
            print(load_bundle(out, precision="fp32", device="cpu").summary())
        else:
            print(load_bundle(args.bundle, precision="fp32", device="cpu").summary())
    except (BundleError, FileNotFoundError, FileExistsError) as error:
        print(f"precontrol bundle: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
