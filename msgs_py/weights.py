"""Signed policy weights on the wire: torch state dict <-> PolicyWeights.

The payload is safetensors (tensors only: nothing is unpickled) and the config is JSON. An HMAC-SHA256 with
a key shared by the run's processes covers the version, format, config and payload, so a receiver loads only
weights the learner made, and by refusing versions that are not newer than the one it holds, never goes
back to an older policy replayed to it. The key comes from the deploy configuration: PRECONTROL_WEIGHTS_KEY
(hex) or PRECONTROL_WEIGHTS_KEY_FILE (a file holding the hex key; the supervisor writes one per run).
"""
import hashlib
import hmac
import json
import os
import secrets
import struct
from dataclasses import dataclass
from pathlib import Path

import safetensors.torch
import torch
from std_msgs.msg import Header

from precontrol_interfaces.msg import PolicyWeights

KEY_ENV = "PRECONTROL_WEIGHTS_KEY"
KEY_FILE_ENV = "PRECONTROL_WEIGHTS_KEY_FILE"
FORMAT = "safetensors"
MIN_KEY_BYTES = 16
SIGNATURE_DOMAIN = b"precontrol-policy-weights-v1\0"


class WeightsRejected(ValueError):
    """Received weights that must not be used; str() is the reason."""


@dataclass
class VerifiedWeights:
    version: int
    config: dict
    state_dict: dict[str, torch.Tensor]


def new_weights_key() -> bytes:
    return secrets.token_bytes(32)


def write_key_file(path: Path, key: bytes) -> None:
    """Write the key as hex, readable by the owner only."""
    path = Path(path)
    path.touch(mode=0o600, exist_ok=True)
    path.chmod(0o600)
    path.write_text(key.hex() + "\n")


def _parse_key(text: str, where: str) -> bytes:
    try:
        key = bytes.fromhex(text.strip())
    except ValueError as error:
        raise ValueError(f"weights key from {where} is not hex: {error}") from None
    if len(key) < MIN_KEY_BYTES:
        raise ValueError(f"weights key from {where} has {len(key)} bytes, needs at least {MIN_KEY_BYTES}")
    return key


def load_weights_key(environ: dict[str, str] = os.environ) -> bytes:
    """The run's weights key from PRECONTROL_WEIGHTS_KEY or PRECONTROL_WEIGHTS_KEY_FILE (in that order)."""
    if environ.get(KEY_ENV):
        return _parse_key(environ[KEY_ENV], KEY_ENV)
    if environ.get(KEY_FILE_ENV):
        path = Path(environ[KEY_FILE_ENV])
        return _parse_key(path.read_text(), str(path))
    raise ValueError(f"no weights key: set {KEY_ENV} (hex) or {KEY_FILE_ENV} (path to a hex key file)")


def _signature(key: bytes, version: int, format_: str, config: str, payload: bytes) -> bytes:
    # Length prefixes keep field boundaries unambiguous: no bytes can move from one field to the next.
    signed = hmac.new(key, SIGNATURE_DOMAIN, hashlib.sha256)
    signed.update(struct.pack(">Q", version))
    for field in (format_.encode(), config.encode()):
        signed.update(struct.pack(">I", len(field)))
        signed.update(field)
    signed.update(payload)
    return signed.digest()


def pack_weights(state_dict: dict[str, torch.Tensor], version: int, key: bytes, config: dict | None = None,
                 header: Header | None = None) -> PolicyWeights:
    """state dict (tensors on any device) -> signed PolicyWeights; config must be JSON-serialisable."""
    payload = safetensors.torch.save({name: tensor.detach().cpu().contiguous()
                                      for name, tensor in state_dict.items()})
    config_json = json.dumps(config or {}, sort_keys=True)
    msg = PolicyWeights(version=version, format=FORMAT, config=config_json)
    if header is not None:
        msg.header = header
    msg.payload = payload
    msg.signature = _signature(key, version, FORMAT, config_json, payload)
    return msg


def verify_weights(msg: PolicyWeights, key: bytes, newer_than: int | None = None) -> VerifiedWeights:
    """Check and unpack PolicyWeights; WeightsRejected with the reason for a bad signature (forged or
    corrupted), an unknown format, a version not newer than `newer_than`, or an unreadable payload."""
    if msg.format != FORMAT:
        raise WeightsRejected(f"weights version {msg.version}: unsupported format {msg.format!r}")
    payload = bytes(msg.payload)
    expected = _signature(key, msg.version, msg.format, msg.config, payload)
    if not hmac.compare_digest(expected, bytes(msg.signature)):
        raise WeightsRejected(f"weights version {msg.version}: bad signature (forged, corrupted or another "
                              f"run's key)")
    if newer_than is not None and msg.version <= newer_than:
        raise WeightsRejected(f"weights version {msg.version} is not newer than {newer_than} (replayed or stale)")
    try:
        state_dict = safetensors.torch.load(payload)
        config = json.loads(msg.config)
    except Exception as error:  # signed but unreadable: a learner bug, still never to be used
        raise WeightsRejected(f"weights version {msg.version}: unreadable payload or config: {error}") from None
    return VerifiedWeights(version=msg.version, config=config, state_dict=state_dict)
