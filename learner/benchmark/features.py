"""Frozen tokens of demonstration frames, computed once per (encoder, task, demonstration set) and cached.

A cache entry is one directory, <cache>/<encoder name>-<encoder hash[:12]>/<task>/, holding `tokens.safetensors`
(the frames' tokens before the final norm, float16, (T, 1 + L, D)) and `manifest.json`, which names the encoder
(its name, the sha256 of its weights and architecture, its manifest where it has one), the demonstrations
(their bag's digest) and the shapes. An entry is used only when all of those match what is asked for now, so a
changed checkpoint or a re-recorded demonstration set is encoded again, and a table with one new encoder
encodes only that encoder.
"""

import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from learner.vision.encoder import FrozenEncoder
from learner.vision.loading import load_vit
from learner.vision.vit import VisionTransformer

CACHE_FORMAT = 2
"""Bumped when the stored tokens change meaning; older entries are then encoded again."""


def encoder_hash(vit: VisionTransformer) -> str:
    """sha256 over a ViT's architecture and weights as fp32 on the CPU (every tensor, in name order): the same
    for an encoder whatever precision or device it later runs in."""
    digest = hashlib.sha256(json.dumps(vit.config.to_dict(), sort_keys=True).encode())
    state = vit.state_dict()
    for name in sorted(state):
        digest.update(name.encode())
        digest.update(state[name].detach().float().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


@dataclass
class NamedEncoder:
    """An encoder of the benchmark: its table name, the frozen runtime and the hash its cache entries carry."""

    name: str
    encoder: FrozenEncoder
    sha256: str


def encoder_name(source: str) -> str:
    """An encoder's name in tables and on disk: the load_encoder source, or a checkpoint path's file stem; for a
    pre-training run's export (RUN/encoder.safetensors, RUN/checkpoint.safetensors) the run folder's name, since
    every run names its files alike."""
    if "/" not in source and not source.endswith((".pth", ".pt", ".safetensors")):
        return source
    path = Path(source)
    return path.parent.name if path.stem in ("encoder", "checkpoint") and path.parent.name else path.stem


def load_named_encoder(source: str, precision: str = "auto") -> NamedEncoder:
    """source: a load_encoder source ("default", "slotmim", "random", a named external model, or a checkpoint path)."""
    vit = load_vit(source)
    sha256 = encoder_hash(vit)  # of the fp32 weights, before FrozenEncoder casts them
    return NamedEncoder(encoder_name(source), FrozenEncoder(vit, precision=precision), sha256)


def bag_digest(bag_dir: Path) -> str:
    """sha256 of a bag directory's files (names, sizes and bytes): the demonstration set's identity."""
    digest = hashlib.sha256()
    for path in sorted(bag_dir.iterdir()):
        if path.is_file():
            digest.update(f"{path.name}:{path.stat().st_size}".encode())
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    digest.update(block)
    return digest.hexdigest()


def cached_tokens(
    cache_dir: Path, named: NamedEncoder, task: str, frames: np.ndarray, demos_digest: str, log=print
) -> torch.Tensor:
    """The tokens (T, 1 + L, D) float16 of `frames` (T, H, W, 3) uint8: read from the cache entry when its manifest
    matches (encoder hash, demonstration digest, frame count, format), else encoded and written."""
    entry = cache_dir / f"{named.name}-{named.sha256[:12]}" / task
    expected = {
        "format": CACHE_FORMAT,
        "encoder": named.name,
        "encoder_sha256": named.sha256,
        "task": task,
        "demonstrations_sha256": demos_digest,
        "frames": int(len(frames)),
        "frame_shape": list(frames.shape[1:]),
    }
    manifest_path, tokens_path = entry / "manifest.json", entry / "tokens.safetensors"
    if manifest_path.is_file() and tokens_path.is_file():
        stored = json.loads(manifest_path.read_text())
        if {k: stored.get(k) for k in expected} == expected:
            return load_file(str(tokens_path))["tokens"]
        log(f"[features] {entry}: cached for other inputs ({_differences(stored, expected)}); encoding again")
    started = time.perf_counter()
    tokens = torch.from_numpy(named.encoder.encode_tokens(frames)).half()
    seconds = time.perf_counter() - started
    entry.mkdir(parents=True, exist_ok=True)
    save_file({"tokens": tokens.contiguous()}, str(tokens_path) + ".tmp")
    os.replace(str(tokens_path) + ".tmp", tokens_path)  # the manifest last: an entry is whole or absent
    manifest = dict(
        expected,
        token_shape=list(tokens.shape[1:]),
        dtype="float16",
        vit_config=named.encoder.config.to_dict(),
        encode_seconds=round(seconds, 2),
        encoded_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    )
    manifest_path.with_suffix(".tmp").write_text(json.dumps(manifest, indent=1))
    os.replace(manifest_path.with_suffix(".tmp"), manifest_path)
    log(f"[features] {named.name} on {task}: {len(frames)} frames encoded in {seconds:.1f} s -> {entry}")
    return tokens


def _differences(stored: dict, expected: dict) -> str:
    return ", ".join(f"{k}: {stored.get(k)!r} != {v!r}" for k, v in expected.items() if stored.get(k) != v)
