"""Envs split over worker processes (one `LocalVecEnv` each) behind the same API as `LocalVecEnv`.

A worker is `python -m sim.worker CONFIG_JSON FIRST_INDEX`, talking over its stdin/stdout in a byte protocol
(no pickle): requests are b"R" (reset), b"Q" + int64 seed (reset re-seeded), b"S" + float32 actions, b"A" + one
byte per env (1: it steps) + float32 actions, b"C" (close); replies are b"O" + the raw bytes of its step records,
or b"E" + length + a traceback. A worker that dies makes the parent raise.
"""

import dataclasses
import itertools
import json
import os
import struct
import subprocess
import sys
import traceback
from typing import IO

import numpy as np

from sim.config import EnvConfig
from sim.vec_env import VecEnvAttributes, split_records

WORKER_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def read_exact(stream: IO[bytes], n: int) -> bytes:
    chunks, left = [], n
    while left:
        chunk = stream.read(left)
        if not chunk:
            raise EOFError(f"stream closed with {left} of {n} bytes unread")
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _pipes(worker: subprocess.Popen[bytes]) -> tuple[IO[bytes], IO[bytes]]:
    """A worker's stdin and stdout, which are set because WorkerVecEnv starts it with both as PIPE."""
    assert worker.stdin is not None and worker.stdout is not None
    return worker.stdin, worker.stdout


def serve(cfg: EnvConfig, first_index: int, requests: IO[bytes], replies: IO[bytes]) -> None:
    """Worker loop: builds the envs, then answers requests until b"C" or end of input."""
    from sim import local_vec_env

    def reply_error() -> None:
        text = traceback.format_exc().encode()
        replies.write(b"E" + struct.pack("<I", len(text)) + text)
        replies.flush()

    try:
        env = local_vec_env(cfg, first_index)
    except Exception:
        reply_error()
        return
    replies.write(b"O")
    replies.flush()
    action_bytes = cfg.num_envs * env.action_dim * 4
    while True:
        command = requests.read(1)
        if command in (b"", b"C"):
            env.close()
            return
        try:
            if command == b"R":
                records = env.reset_records()
            elif command == b"Q":
                (seed,) = struct.unpack("<q", read_exact(requests, 8))
                records = env.reset_records(seed)
            elif command in (b"S", b"A"):
                active = None
                if command == b"A":
                    active = np.frombuffer(read_exact(requests, cfg.num_envs), np.uint8).astype(bool)
                actions = np.frombuffer(read_exact(requests, action_bytes), np.float32)
                records = env.step_records(actions.reshape(cfg.num_envs, env.action_dim), active)
            else:
                raise ValueError(f"unknown worker command {command!r}")
            replies.write(b"O" + records.tobytes())
            replies.flush()
        except Exception:
            reply_error()


class WorkerVecEnv(VecEnvAttributes):
    """cfg.num_envs envs split as evenly as possible over num_workers processes; env i keeps seed + i."""

    def __init__(self, cfg: EnvConfig, num_workers: int):
        if not 1 <= num_workers <= cfg.num_envs:
            raise ValueError(f"num_workers must be in 1..num_envs={cfg.num_envs}, got {num_workers}")
        from sim import env_layout

        layout, self.dtype = env_layout(cfg)
        self._set_attributes(cfg, layout)
        sizes = [cfg.num_envs // num_workers + (k < cfg.num_envs % num_workers) for k in range(num_workers)]
        starts = np.cumsum([0] + sizes[:-1])
        env = dict(os.environ, **WORKER_ENV)
        self.workers: list[subprocess.Popen[bytes]] = []
        self.sizes = sizes
        for start, size in zip(starts, sizes, strict=True):
            part = dataclasses.replace(cfg, num_envs=size)
            self.workers.append(
                subprocess.Popen(
                    [sys.executable, "-m", "sim.worker", json.dumps(dataclasses.asdict(part)), str(start)],
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    env=env,
                    cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                )
            )
        for k in range(num_workers):
            self._receive(k, 0)

    def _receive(self, k: int, num_records: int) -> np.ndarray:
        worker = self.workers[k]
        _, replies = _pipes(worker)
        try:
            status = read_exact(replies, 1)
            if status == b"E":
                (length,) = struct.unpack("<I", read_exact(replies, 4))
                raise RuntimeError(f"sim worker {k} (pid {worker.pid}) failed:\n{read_exact(replies, length).decode()}")
            return np.frombuffer(read_exact(replies, num_records * self.dtype.itemsize), self.dtype)
        except (EOFError, BrokenPipeError) as e:
            code = worker.wait(timeout=10)
            self.close()
            raise RuntimeError(f"sim worker {k} (pid {worker.pid}) died with exit code {code}") from e

    def _request(self, payloads: list[bytes]) -> np.ndarray:
        if not self.workers:
            raise RuntimeError(f"{self.task}: the worker env is closed (or one of its workers died)")
        for k, (worker, payload) in enumerate(zip(self.workers, payloads, strict=True)):
            requests, _ = _pipes(worker)
            try:
                requests.write(payload)
                requests.flush()
            except BrokenPipeError:
                self._receive(k, 0)  # raises with the worker's exit code
        # Read every worker's reply before raising, so that one worker's error leaves the others in step.
        parts, first_error = [], None
        for k, n in enumerate(self.sizes):
            try:
                parts.append(self._receive(k, n))
            except RuntimeError as e:
                if not self.workers:  # a worker died and close() ran: nothing more to read
                    raise
                first_error = first_error or e
        if first_error:
            raise first_error
        return np.concatenate(parts)

    def reset(self, seed: int | None = None):
        """As LocalVecEnv.reset: with `seed`, env i (whichever worker runs it) is re-seeded with seed + i."""
        request = b"R" if seed is None else b"Q" + struct.pack("<q", seed)
        return split_records(self._request([request] * len(self.workers)))[0]

    def step(self, actions, active=None):
        """As InProcessVecEnv.step; with `active`, each worker steps only its active envs."""
        actions, mask = self.check_actions(actions), self.check_active(active)
        bounds = list(itertools.pairwise(np.cumsum([0] + self.sizes)))
        if mask is None:
            payloads = [b"S" + actions[a:b].tobytes() for a, b in bounds]
        else:
            payloads = [b"A" + mask[a:b].astype(np.uint8).tobytes() + actions[a:b].tobytes() for a, b in bounds]
        return split_records(self._request(payloads))

    def close(self) -> None:
        for worker in self.workers:
            requests, _ = _pipes(worker)
            if worker.poll() is None:
                try:
                    requests.write(b"C")
                    requests.close()
                except (BrokenPipeError, ValueError):
                    pass
        for worker in self.workers:
            try:
                worker.wait(timeout=10)
            except subprocess.TimeoutExpired:
                worker.kill()
                worker.wait()
            _pipes(worker)[1].close()
        self.workers = []

    def __del__(self):
        if getattr(self, "workers", None):
            self.close()


def main() -> None:
    cfg = EnvConfig(**json.loads(sys.argv[1]))
    serve(cfg, int(sys.argv[2]), sys.stdin.buffer, sys.stdout.buffer)


if __name__ == "__main__":
    main()
