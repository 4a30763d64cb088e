"""The key that signs policy weights (msgs_py/weights.py), shared by all processes of a run.

It comes from the deploy configuration: PRECONTROL_WEIGHTS_KEY (hex) or PRECONTROL_WEIGHTS_KEY_FILE (a file
holding the hex key; the supervisor writes one per run). Kept apart from weights.py so that the supervisor
handles keys without importing torch.
"""
import os
import secrets
from pathlib import Path

KEY_ENV = "PRECONTROL_WEIGHTS_KEY"
KEY_FILE_ENV = "PRECONTROL_WEIGHTS_KEY_FILE"
MIN_KEY_BYTES = 16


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
