"""Fast moves between numpy arrays and message array fields.

rclpy checks every element of a numpy array or list assigned to an array field (~0.6 s per MB), but takes
`bytes` (uint8[]) and `array.array` (numeric arrays) whole, so senders go through these helpers. Receivers
view fields with np.frombuffer: zero-copy and read-only, valid while the message lives.
"""
import array

import numpy as np


def float32_field(values: np.ndarray) -> array.array:
    """Any-shape numeric array -> array.array('f') for a float32[] field (flattened row-major)."""
    return array.array("f", np.ascontiguousarray(values, dtype=np.float32).tobytes())


def uint32_field(values: np.ndarray) -> array.array:
    """Any-shape integer array -> array.array('I') for a uint32[] field (flattened row-major)."""
    return array.array("I", np.ascontiguousarray(values, dtype=np.uint32).tobytes())


def bool_field(values: np.ndarray) -> list[bool]:
    """(N,) array -> list of bools for a bool[] field (rclpy takes no buffer for bool[])."""
    return np.asarray(values, dtype=bool).ravel().tolist()


def read_array(field, dtype, shape: tuple[int, ...], what: str) -> np.ndarray:
    """View a received array field as `shape`; ValueError naming `what` when the length does not match."""
    flat = np.frombuffer(field, dtype=dtype)
    expected = int(np.prod(shape))
    if flat.size != expected:
        raise ValueError(f"{what}: {flat.size} values, expected {expected} for shape {shape}")
    return flat.reshape(shape)


def read_bools(field, length: int, what: str) -> np.ndarray:
    """A received bool[] field as a (length,) bool array; ValueError naming `what` on a length mismatch."""
    if len(field) != length:
        raise ValueError(f"{what}: {len(field)} values, expected {length}")
    return np.array(field, dtype=bool)
