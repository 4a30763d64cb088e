"""Fast moves between numpy arrays and message array fields.

rclpy checks every element of a numpy array or list assigned to an array field (slow for large
arrays: docs/results/node-overheads.md), but takes `bytes` (uint8[]) and `array.array` (numeric arrays) whole, so
senders go through these helpers. Receivers view fields with np.frombuffer: zero-copy and read-only, valid while
the message lives.
"""

import array

import numpy as np


def float32_field(values: np.ndarray) -> array.array:
    """Any-shape numeric array -> array.array('f') for a float32[] field (flattened row-major)."""
    return array.array("f", np.ascontiguousarray(values, dtype=np.float32).tobytes())


def float16_field(values: np.ndarray) -> array.array:
    """Any-shape float array -> array.array('H') of IEEE half-precision bit patterns for a uint16[] field
    (flattened row-major; ROS has no float16 type); ValueError for a value half precision cannot hold."""
    with np.errstate(over="ignore"):  # counted below
        half = np.ascontiguousarray(values, dtype=np.float16)
    overflow = np.isinf(half) & np.isfinite(np.asarray(values))
    if overflow.any():
        raise ValueError(f"{int(overflow.sum())} values beyond half precision's +-65504")
    return array.array("H", half.tobytes())


def uint32_field(values: np.ndarray) -> array.array:
    """Any-shape integer array -> array.array('I') for a uint32[] field (flattened row-major)."""
    return array.array("I", np.ascontiguousarray(values, dtype=np.uint32).tobytes())


def bool_field(values: np.ndarray) -> list[bool]:
    """(N,) array -> list of bools for a bool[] field (rclpy takes no buffer for bool[])."""
    return np.asarray(values, dtype=bool).ravel().tolist()


MAX_MAGNITUDE = 1e6
"""The largest |value| a bounded field may hold (read_array): far beyond any observation, action, reward, value or
log-probability of the graph's tasks, and small enough that a policy's layers stay far from float32's overflow on
it. A byte flipped in transit easily makes a finite 1e38, and such a value turns a policy's output into NaN."""


def read_array(field, dtype, shape: tuple[int, ...], what: str, bounded: bool = False) -> np.ndarray:
    """View a received array field as `shape`; ValueError naming `what` when the length does not match, or, with
    `bounded`, when a value is NaN, infinite or beyond +-MAX_MAGNITUDE (one such value poisons a policy or a PPO
    update)."""
    flat = np.frombuffer(field, dtype=dtype)
    expected = int(np.prod(shape))
    if flat.size != expected:
        raise ValueError(f"{what}: {flat.size} values, expected {expected} for shape {shape}")
    if bounded:
        check_bounded(flat, what)
    return flat.reshape(shape)


def check_bounded(values: np.ndarray, what: str) -> None:
    """ValueError naming `what` when a value of a float32 or float64 array is NaN, infinite or beyond
    +-MAX_MAGNITUDE (half precision cannot hold the bound: convert first)."""
    outside = ~(np.abs(values) <= MAX_MAGNITUDE)  # NaN compares false
    if outside.any():
        raise ValueError(
            f"{what}: {int(outside.sum())} non-finite or out-of-bounds values (beyond +-{MAX_MAGNITUDE:g})"
        )


def check_dim(what: str, got: int, expected: int | None) -> None:
    """ValueError naming `what` when a received dimension differs from the one the receiver works with."""
    if expected is not None and got != expected:
        raise ValueError(f"{what} is {got}, expected {expected}")


def read_bools(field, length: int, what: str) -> np.ndarray:
    """A received bool[] field as a (length,) bool array; ValueError naming `what` on a length mismatch."""
    if len(field) != length:
        raise ValueError(f"{what}: {len(field)} values, expected {length}")
    return np.array(field, dtype=bool)
