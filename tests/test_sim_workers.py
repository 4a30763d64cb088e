"""Envs in worker processes: same results as in-process, clean close, a crashed worker raises."""

import os
import signal

import numpy as np
import pytest

from sim import EnvConfig, make_vec_env
from sim.vec_env import LocalVecEnv
from sim.worker import WorkerVecEnv


def test_worker_envs_equal_in_process_envs(vec_env):
    config = dict(task="FrankaMove", num_envs=3, image_size=16, seed=11)
    actions = np.random.default_rng(1).uniform(-1, 1, (25, 3, 9)).astype(np.float32)
    local, workers = vec_env(**config), vec_env(num_workers=2, **config)
    assert isinstance(local, LocalVecEnv) and isinstance(workers, WorkerVecEnv)
    assert (workers.num_envs, workers.action_dim, workers.state_dim, workers.joint_names) == (
        local.num_envs,
        local.action_dim,
        local.state_dim,
        local.joint_names,
    )
    a, b = local.reset(), workers.reset()
    np.testing.assert_array_equal(a.state, b.state)
    for step_actions in actions:
        (a, ra, da, ia), (b, rb, db, ib) = local.step(step_actions), workers.step(step_actions)
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.joint_position, b.joint_position)
        np.testing.assert_array_equal(ra, rb)
        np.testing.assert_array_equal(da, db)
        for key in ia:
            np.testing.assert_array_equal(ia[key], ib[key])


def test_close_stops_the_workers():
    env = make_vec_env(EnvConfig(task="FrankaReach", num_envs=2, image_size=0), num_workers=2)
    processes = list(env.workers)
    env.reset()
    env.close()
    assert all(p.poll() == 0 for p in processes)


def test_crashed_worker_raises_a_clear_error(vec_env):
    env = vec_env(num_workers=2, task="FrankaReach", num_envs=2, image_size=0)
    env.reset()
    processes = list(env.workers)
    victim = processes[1]
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    with pytest.raises(RuntimeError, match=r"sim worker 1 \(pid \d+\) died with exit code -9"):
        env.step(np.zeros((2, 9), np.float32))
    assert all(p.poll() is not None for p in processes)  # the survivor was stopped too
    with pytest.raises(RuntimeError, match="closed"):
        env.step(np.zeros((2, 9), np.float32))


def test_worker_count_is_checked():
    with pytest.raises(ValueError, match="num_workers"):
        make_vec_env(EnvConfig(task="FrankaReach", num_envs=2, image_size=0), num_workers=3)


@pytest.mark.parametrize("num_workers", [1, 2])
def test_envs_outside_the_active_mask_hold_their_state(vec_env, num_workers):
    """A paused env is not stepped, its rows are zeros and not done, and it resumes where it stopped: its k-th
    active step gives what the k-th step of an env never paused gives."""
    steps, n = 12, 3
    config = dict(task="FrankaReach", num_envs=n, image_size=16, seed=5)
    actions = np.random.default_rng(2).uniform(-1, 1, (steps, n, 9)).astype(np.float32)
    masks = np.random.default_rng(3).random((steps, n)) < 0.5
    masks[0] = True  # every env steps at least once
    masked, plain = vec_env(num_workers=num_workers, **config), vec_env(**config)
    masked.reset()
    plain.reset()
    active_rows: list[list[np.ndarray]] = [[] for _ in range(n)]
    for t in range(steps):
        obs, reward, done, _ = masked.step(actions[t], masks[t])
        paused = ~masks[t]
        assert not done[paused].any() and not reward[paused].any() and not obs.image[paused].any()
        for i in np.flatnonzero(masks[t]):
            active_rows[i].append(obs.state[i])
    # The plain env's k-th step gives env i the action of env i's k-th active step.
    own_actions = [actions[np.flatnonzero(masks[:, i]), i] for i in range(n)]
    for k in range(max(len(a) for a in own_actions)):
        step_actions = np.stack([a[min(k, len(a) - 1)] for a in own_actions])
        obs, _, _, _ = plain.step(step_actions)
        for i in range(n):
            if k < len(active_rows[i]):
                np.testing.assert_array_equal(active_rows[i][k], obs.state[i])


def test_the_active_mask_is_checked(vec_env):
    env = vec_env(task="FrankaReach", num_envs=2, image_size=0)
    env.reset()
    with pytest.raises(ValueError, match="active must be a \\(2,\\) bool mask"):
        env.step(np.zeros((2, 9), np.float32), np.ones(3, bool))
