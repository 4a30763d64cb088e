"""The policy node's encoder thread: the newest camera frame in, its embedding out, off the command timer's thread.

A frame that arrives while the encoder is busy replaces the waiting one (counted in `skipped`), so the policy
always sees the newest image and the watchdog sees how old it is; the thread runs at a lower CPU priority than
the rest of the process, so that under contention the fixed-rate command timer wins.
"""
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

ENCODER_NICENESS = 3
"""How much nicer (lower CPU priority) the encoder thread is than the command thread (Linux)."""


@dataclass(frozen=True)
class Frame:
    pixels: np.ndarray
    """(H, W, 3) uint8, a view of the message's buffer."""
    bgr: bool
    stamp: object
    """The image's header stamp (builtin_interfaces/Time)."""
    received: float
    """time.monotonic() at arrival: the watchdog's clock (robot and camera clocks may differ from ours)."""
    sequence: int


@dataclass(frozen=True)
class Embedded:
    embedding: np.ndarray
    received: float
    stamp: object
    sequence: int


class EncoderWorker:
    """Runs the encoder on the newest camera frame in a thread of its own, so that the fixed-rate command timer
    never waits for inference; a frame that arrives while the encoder is busy replaces the waiting one (counted
    in `skipped`): the policy always sees the newest image, and the watchdog sees how old it is."""

    def __init__(self, embed, on_done, logger):
        self.embed, self.on_done, self.logger = embed, on_done, logger
        self.pending: Frame | None = None
        self.sequence = 0
        self.skipped = 0
        self.condition = threading.Condition()
        self.closed = False
        self.thread = threading.Thread(target=self._run, name="encoder", daemon=True)
        self.thread.start()

    def submit(self, pixels: np.ndarray, bgr: bool, stamp, received: float) -> None:
        with self.condition:
            if self.pending is not None:
                self.skipped += 1
            self.sequence += 1
            self.pending = Frame(pixels, bgr, stamp, received, self.sequence)
            self.condition.notify()

    def _run(self) -> None:
        # Under CPU contention the command timer must win over the encoder: a late image only ages (and the
        # watchdog sees it), a late command period is a robot that is not being told to hold.
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                           min(19, os.getpriority(os.PRIO_PROCESS, 0) + ENCODER_NICENESS))
        except (AttributeError, OSError):  # not Linux: threads share the process priority
            pass
        while True:
            with self.condition:
                self.condition.wait_for(lambda: self.pending is not None or self.closed)
                if self.closed:
                    return
                frame, self.pending = self.pending, None
            started, cpu_started = time.perf_counter(), time.thread_time()
            try:
                embedding = self.embed(frame.pixels, frame.bgr)
            except Exception as error:  # a frame the encoder cannot take must not end the thread
                self.logger.error(f"encoder failed on a frame: {type(error).__name__}: {error}",
                                  throttle_duration_sec=5.0)
                continue
            self.on_done(frame, embedding, time.perf_counter() - started, time.thread_time() - cpu_started)

    def close(self) -> None:
        with self.condition:
            self.closed = True
            self.condition.notify()
        self.thread.join(timeout=5.0)
