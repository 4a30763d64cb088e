"""Checkpoints: real safetensors + JSON files, round trip, exact resume of PPO and of the trainer."""

import json

import pytest
import torch
from ppo_toy_task import make_toy_env
from safetensors.torch import load_file

from learner.metrics import read_metrics
from learner.rl.actor_critic import ActorCritic, ActorCriticSpec
from learner.rl.checkpoint import checkpoint_paths, load_checkpoint, load_policy, save_checkpoint
from learner.rl.config import PPOConfig
from learner.rl.ppo import PPO
from learner.rl.rollout import Batch
from learner.rl.train import TrainConfig, train


def _batch(seed: int, size: int = 256) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs={"state": torch.randn(size, 6, generator=g)},
        actions=torch.randn(size, 3, generator=g),
        log_probs=-torch.rand(size, generator=g) - 3.0,
        values=torch.randn(size, generator=g),
        advantages=torch.randn(size, generator=g),
        returns=torch.randn(size, generator=g),
    )


def _trained_ppo() -> PPO:
    torch.manual_seed(0)
    ppo = PPO(
        ActorCritic(ActorCriticSpec("oracle", action_dim=3, state_dim=6)),
        PPOConfig(num_iterations=10, num_epochs=2, seed=3),
    )
    for seed in range(3):
        ppo.update(_batch(seed))
    return ppo


def test_round_trip_restores_model_optimizer_schedule_and_trainer_state(tmp_path):
    ppo = _trained_ppo()
    trainer_state = {"global_step": 12345, "iteration": 3, "seed": 7}
    save_checkpoint(tmp_path / "ckpt", ppo, trainer_state)
    tensor_path, json_path = checkpoint_paths(tmp_path / "ckpt")
    assert tensor_path.is_file() and json_path.is_file()
    meta = json.loads(json_path.read_text())
    assert meta["ppo_iteration"] == 3 and meta["ppo_config"]["value_coef"] == 2.0
    assert any(key.startswith("optimizer/") for key in load_file(str(tensor_path)))

    restored, restored_state = load_checkpoint(tmp_path / "ckpt.json")  # either file of the pair names it
    assert restored_state == trainer_state
    assert restored.iteration == 3 and restored.learning_rate() == pytest.approx(ppo.learning_rate())
    for (name, a), b in zip(
        ppo.actor_critic.state_dict().items(), restored.actor_critic.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name
    original_adam, restored_adam = ppo.optimizer.state_dict(), restored.optimizer.state_dict()
    for index, param_state in original_adam["state"].items():
        for key, value in param_state.items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(restored_adam["state"][index][key])), key
    policy = load_policy(tmp_path / "ckpt")
    assert not policy.training
    obs = {"state": torch.randn(4, 6)}
    torch.testing.assert_close(policy.act_deterministic(obs), ppo.actor_critic.act_deterministic(obs))


@pytest.mark.parametrize("pooling", ["map", "keypoints"])
def test_round_trip_of_a_token_pooling_policy(tmp_path, pooling):
    torch.manual_seed(0)
    spec = ActorCriticSpec("pixels", action_dim=3, embed_dim=32, proprio_dim=5, pooling=pooling, num_tokens=16)
    ppo = PPO(ActorCritic(spec), PPOConfig(num_iterations=10, num_epochs=1, num_minibatches=2))
    g = torch.Generator().manual_seed(1)
    obs = {"tokens": torch.randn(64, 16, 32, generator=g), "proprio": torch.randn(64, 5, generator=g)}
    batch = Batch(obs, torch.randn(64, 3, generator=g), -torch.rand(64, generator=g) - 3.0, *torch.randn(3, 64))
    ppo.update(batch)  # the pooling's weights differ from their initialisation
    save_checkpoint(tmp_path / "ckpt", ppo, {})
    policy = load_policy(tmp_path / "ckpt")
    assert policy.spec == spec and (policy.token_pooling if pooling == "map" else policy.keypoints) is not None
    torch.testing.assert_close(policy.act_deterministic(obs), ppo.actor_critic.act_deterministic(obs))


def test_resumed_ppo_makes_the_same_next_update(tmp_path):
    ppo = _trained_ppo()
    save_checkpoint(tmp_path / "ckpt", ppo, {})
    next_batch = _batch(100)
    metrics = ppo.update(next_batch)
    sampled = ppo.actor_critic.act({"state": torch.ones(2, 6)})[0]  # the global RNG was restored as well

    resumed, _ = load_checkpoint(tmp_path / "ckpt")
    resumed_metrics = resumed.update(next_batch)
    resumed_sampled = resumed.actor_critic.act({"state": torch.ones(2, 6)})[0]
    assert resumed_metrics == metrics
    for a, b in zip(ppo.actor_critic.parameters(), resumed.actor_critic.parameters(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(sampled, resumed_sampled)


def test_bad_checkpoints_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_checkpoint(tmp_path / "missing")
    (tmp_path / "other.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a precontrol-ppo-checkpoint"):
        load_checkpoint(tmp_path / "other")
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "bad", _trained_ppo(), {"not json": object()})
    assert not list(tmp_path.glob("bad*"))


def test_trainer_resume_continues_counters_and_schedule(tmp_path):
    cfg = TrainConfig(
        task="PointReach",
        obs_kind="oracle",
        num_envs=8,
        horizon=16,
        total_steps=8 * 16 * 4,
        run_dir=str(tmp_path),
        checkpoint_every=2,
        eval_envs=4,
        eval_episodes=4,
    )
    train(cfg, PPOConfig(), make_env=make_toy_env)
    first_rows = read_metrics(tmp_path / "metrics.jsonl")
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in first_rows[:2]))

    train(
        TrainConfig(task="ignored", resume=str(tmp_path / "checkpoints" / "iter_000002")),
        PPOConfig(),
        make_env=make_toy_env,
    )
    rows = read_metrics(tmp_path / "metrics.jsonl")
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    assert [r["global_step"] for r in rows] == [128, 256, 384, 512]
    # The cosine schedule continues where it was: same learning rate at iterations 3 and 4 as the first run.
    assert [r["charts/learning_rate"] for r in rows[2:]] == [r["charts/learning_rate"] for r in first_rows[2:]]
