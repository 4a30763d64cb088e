"""learner.rl.evaluate on real PyBullet FrankaReach: a quota of episodes per env, success from each episode's own
outcome, with the scripted expert as the policy that succeeds and standing still as the one that does not."""

import numpy as np
import pytest

from learner.rl.evaluate import evaluate
from sim.experts import make_expert


@pytest.fixture
def reach(vec_env):
    """Two in-process FrankaReach envs and their scripted expert."""
    env = vec_env(task="FrankaReach", num_envs=2, image_size=0, seed=0)
    expert = make_expert(env)
    yield env, expert
    expert.close()


def test_success_rate_is_the_fraction_of_episodes_that_succeeded(reach):
    env, expert = reach
    assert evaluate(env, expert.act, 4).success_rate == 1.0
    # The expert in env 0 only: its two episodes succeed, env 1's two do not.
    one_env = evaluate(env, lambda obs: expert.act(obs) * np.array([[1.0], [0.0]], np.float32), 4)
    assert (one_env.num_episodes, one_env.success_rate) == (4, 0.5)


def test_each_env_finishes_its_quota_of_episodes(reach):
    env, _ = reach
    still = evaluate(env, lambda obs: np.zeros((2, env.action_dim), np.float32), 3)
    # ceil(3 / 2) = 2 full-length (200-step) episodes of each env, none at the goal.
    assert (still.num_episodes, still.env_steps, still.mean_length, still.success_rate) == (4, 800, 200.0, 0.0)
    with pytest.raises(ValueError, match="num_episodes must be positive"):
        evaluate(env, lambda obs: np.zeros((2, env.action_dim), np.float32), 0)


def test_an_env_that_finished_its_quota_steps_no_more(vec_env):
    """Episodes ending at success: the evaluation simulates each counted episode's steps, not N times the
    longest one's."""
    env = vec_env(task="FrankaReach", num_envs=2, image_size=0, seed=0, end_on_success=True)
    expert = make_expert(env)
    try:
        # The expert acts in env 0 (done at its success), env 1 stands still for its full 200 steps.
        result = evaluate(env, lambda obs: expert.act(obs) * np.array([[1.0], [0.0]], np.float32), 2)
    finally:
        expert.close()
    assert result.success_rate == 0.5 and result.mean_length < 200
    assert result.env_steps == round(2 * result.mean_length) < 2 * 200
