"""The policy node's encoder thread: the camera's rhythm tells the command timer when a frame is due."""
import time

import numpy as np

from nodes.frame_encoder import EncoderWorker


def settled(worker: EncoderWorker, timeout: float = 5.0) -> bool:
    """Wait until the worker has no frame waiting or in hand."""
    deadline = time.monotonic() + timeout
    while worker.pending is not None or worker.encoding_since is not None:
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


def submit_camera(worker: EncoderWorker, interval: float, last: float, frames: int = 5) -> None:
    """`frames` frames `interval` apart, the last one received at `last` (time.monotonic())."""
    for k in range(frames):
        worker.submit(np.zeros((2, 2, 3), np.uint8), False, None, last - (frames - 1 - k) * interval)


def test_ready_within_expects_the_next_frame_by_the_camera_rhythm():
    embedded = []
    worker = EncoderWorker(lambda pixels, bgr: np.zeros(4, np.float32), lambda e, s, c: embedded.append(e), None)
    try:
        assert not worker.ready_within(1.0)  # no frame yet: no rhythm to go by
        submit_camera(worker, 0.1, time.monotonic())  # a 10 Hz camera, its last frame just now
        assert settled(worker) and embedded
        # The next frame is due 0.1 s after the last one: within 0.15 s, not within 0.05 s.
        assert worker.ready_within(0.15)
        assert not worker.ready_within(0.05)
        assert not worker.ready_within(0.15, by_rhythm=False)  # nothing in the encoder
        submit_camera(worker, 0.1, time.monotonic() - 0.2)  # its last frame two intervals ago: it has stopped
        assert settled(worker)
        assert not worker.ready_within(1.0)
    finally:
        worker.close()
