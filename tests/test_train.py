"""The trainer end to end on real PyBullet FrankaReach, and its command line."""

import copy
import csv
import json
import math
from dataclasses import dataclass
from typing import Any

import pytest
import torch

from learner.metrics import read_metrics
from learner.rl.actor_critic import ActorCritic, ActorCriticSpec, pixels_spec
from learner.rl.checkpoint import load_policy, save_checkpoint
from learner.rl.config import PPOConfig
from learner.rl.envs import EpisodeWindow, make_sim_env
from learner.rl.evaluate import main as evaluate_main
from learner.rl.observation import PolicyObservation
from learner.rl.ppo import PPO
from learner.rl.rollout import RolloutStorage
from learner.rl.train import build_parser, collect_rollout, main
from learner.vision.encoder import FrozenEncoder, load_encoder
from learner.vision.pooling import SpatialSoftArgmax

REQUIRED_METRICS = (
    "charts/episodic_return",
    "charts/success_rate",
    "charts/SPS",
    "losses/approx_kl",
    "losses/clip_fraction",
    "losses/value_loss",
    "losses/explained_variance",
)


def test_trainer_runs_frankareach_and_writes_its_records(tmp_path, capsys):
    run_dir = tmp_path / "run"
    main(
        [
            "--obs-kind",
            "oracle",
            "--num-envs",
            "4",
            "--num-workers",
            "2",
            "--horizon",
            "8",
            "--total-steps",
            "64",
            "--eval-envs",
            "2",
            "--eval-episodes",
            "2",
            "--eval-every",
            "2",
            "--checkpoint-every",
            "1",
            "--num-minibatches",
            "2",
            "--init-std",
            "0.3",
            "--run-dir",
            str(run_dir),
        ]
    )
    out = capsys.readouterr().out
    assert "[train] iter 2/2 | steps 64/64" in out and "steps/s" in out and "ETA" in out and "success" in out

    rows = read_metrics(run_dir / "metrics.jsonl")
    assert [r["iteration"] for r in rows] == [1, 2]
    for key in REQUIRED_METRICS:
        assert key in rows[0], key
    assert rows[0]["eval/success_rate"] is None and rows[1]["eval/success_rate"] is not None
    with (run_dir / "metrics.csv").open() as f:
        csv_rows = list(csv.DictReader(f))
    assert len(csv_rows) == 2 and float(csv_rows[1]["global_step"]) == 64
    assert csv_rows[0]["eval/success_rate"] == ""
    assert float(csv_rows[1]["eval/success_rate"]) == rows[1]["eval/success_rate"]

    assert (run_dir / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((run_dir / "eval.json").read_text())["final (deterministic)"]
    assert summary["task"] == "FrankaReach" and summary["env_steps"] == 64 and summary["episodes"] == 2
    # The last periodic evaluation and the final one: the same policy on the same evaluation seeds.
    assert summary["success_rate"] == rows[1]["eval/success_rate"]
    assert summary["mean_return"] == pytest.approx(rows[1]["eval/episodic_return"], rel=1e-6)
    assert "| final (deterministic) | FrankaReach |" in (run_dir / "eval.md").read_text()

    config = json.loads((run_dir / "config.json").read_text())
    assert config["ppo"]["num_iterations"] == 2 and config["ppo"]["value_coef"] == 2.0
    policy = load_policy(run_dir / "checkpoints" / "iter_000002")
    assert policy.spec.state_dim == 27 and policy.spec.action_dim == 9 and policy.spec.init_std == 0.3
    evaluate_main(
        [str(run_dir / "checkpoints" / "iter_000002"), "--episodes", "2", "--num-envs", "2", "--num-workers", "1"]
    )
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["task"] == "FrankaReach" and result["num_episodes"] == 2
    # Offline, the saved policy on the run's evaluation seeds does what the trainer's final evaluation saw.
    assert (result["success_rate"], result["mean_length"]) == (summary["success_rate"], summary["mean_length"])
    assert result["mean_return"] == pytest.approx(summary["mean_return"], rel=1e-4)


def test_command_line_help_and_bad_values(capsys):
    help_text = build_parser().format_help()
    assert "--learning-rate" in help_text and "Adam step size" in help_text and "--bootstrap-on-timeout" in help_text
    with pytest.raises(SystemExit, match="obs_kind"):
        main(["--obs-kind", "rgb"])
    with pytest.raises(SystemExit, match="total_steps"):
        main(["--total-steps", "10"])


def test_pixel_rollout_stores_embeddings_and_updates():
    torch.set_num_threads(1)  # as the trainer does: more threads than free cores stall on a busy machine
    encoder = load_encoder("random")
    env = make_sim_env("FrankaReach", num_envs=2, image_size=encoder.image_size, seed=0, num_workers=1)
    try:
        model = ActorCritic(
            ActorCriticSpec("pixels", env.action_dim, embed_dim=encoder.embed_dim, proprio_dim=env.proprio_dim)
        )
        model.load_final_norm(encoder.final_norm_state())
        to_policy_obs = PolicyObservation("pixels", encoder)
        storage = RolloutStorage(4, 2, model.spec.obs_shapes, env.action_dim)
        first_obs = env.reset()
        next_obs = collect_rollout(env, model, storage, to_policy_obs(first_obs), to_policy_obs, EpisodeWindow())
    finally:
        env.close()
    assert set(storage.obs) == {"embedding", "proprio"}  # features only: no image tensor in the storage
    torch.testing.assert_close(storage.obs["embedding"][0], torch.as_tensor(encoder.encode(first_obs.image)))
    assert storage.obs["embedding"][1:].std(dim=0).max() > 0  # a new embedding each step
    batch = storage.batch(model.value(next_obs).detach(), PPOConfig())
    metrics = PPO(model, PPOConfig(num_minibatches=2)).update(batch)
    assert math.isfinite(metrics["losses/value_loss"])
    assert not torch.equal(model.embedding_norm.weight.detach(), encoder.final_norm_state()["weight"])


def test_keypoints_put_a_salient_patch_at_its_image_coordinates():
    """What mean pooling cannot say: where a thing is. One patch token stands out on the score's direction; each
    keypoint that scores it lands on that patch's centre, and moves with it."""
    keypoints = SpatialSoftArgmax(dim=8, num_keypoints=2, num_patches=16)  # a 4 x 4 grid
    with torch.no_grad():
        keypoints.scores.weight.zero_()
        keypoints.scores.bias.zero_()
        keypoints.scores.weight[0, 0] = 1.0  # keypoint 0 follows feature 0; keypoint 1 sees nothing
    tokens = torch.zeros(2, 16, 8)
    tokens[0, 1 * 4 + 2, 0] = 50.0  # row 1, column 2
    tokens[1, 3 * 4 + 0, 0] = 50.0  # row 3, column 0
    out = keypoints(tokens)
    assert out.shape == (2, 4)
    torch.testing.assert_close(out[:, :2], torch.tensor([[0.25, -0.25], [-0.75, 0.75]]))
    torch.testing.assert_close(out[:, 2:], torch.zeros(2, 2))  # uniform weights: the grid's centre
    assert torch.equal(tokens[0].mean(0), tokens[1].mean(0))  # the mean cannot tell the two apart
    with pytest.raises(ValueError, match="square grid"):
        SpatialSoftArgmax(dim=8, num_keypoints=2, num_patches=12)


@dataclass
class PixelRollout:
    """A 4-step rollout of 2 FrankaReach envs under a fresh pixels policy on the random-init encoder."""

    encoder: FrozenEncoder
    spec: ActorCriticSpec
    model: ActorCritic
    storage: RolloutStorage
    first_obs: Any
    next_obs: dict[str, torch.Tensor]
    action_dim: int
    state_dim: int


def pixel_rollout(pooling: str = "embedding", asymmetric_critic: bool = False, **spec_fields) -> PixelRollout:
    """asymmetric_critic: the critic reads the env's oracle state (critic_state_dim), which the policy observation
    then carries; spec_fields: further ActorCriticSpec fields."""
    torch.set_num_threads(1)
    encoder = load_encoder("random")
    env = make_sim_env("FrankaReach", num_envs=2, image_size=encoder.image_size, seed=0, num_workers=1)
    try:
        spec = pixels_spec(
            env.action_dim,
            env.proprio_dim,
            encoder,
            pooling,
            critic_state_dim=env.state_dim if asymmetric_critic else 0,
            **spec_fields,
        )
        model = ActorCritic(spec)
        to_policy_obs = PolicyObservation("pixels", encoder, pooling, with_state=asymmetric_critic)
        storage = RolloutStorage(4, 2, spec.obs_shapes, env.action_dim)
        first_obs = env.reset()
        next_obs = collect_rollout(env, model, storage, to_policy_obs(first_obs), to_policy_obs, EpisodeWindow())
    finally:
        env.close()
    return PixelRollout(encoder, spec, model, storage, first_obs, next_obs, env.action_dim, env.state_dim)


def test_keypoints_pooling_trains_its_scores_on_patch_tokens():
    run = pixel_rollout("keypoints")
    model, spec, storage, encoder, next_obs = run.model, run.spec, run.storage, run.encoder, run.next_obs
    assert set(storage.obs) == {"tokens", "proprio"}
    assert model.keypoints is not None
    assert model.embedding_projection.in_features == encoder.embed_dim + 2 * spec.num_keypoints
    scores = model.keypoints.scores.weight.detach().clone()
    batch = storage.batch(model.value(next_obs).detach(), PPOConfig())
    PPO(model, PPOConfig(num_minibatches=2)).update(batch)
    assert not torch.equal(model.keypoints.scores.weight.detach(), scores)


def test_map_pooling_rollout_stores_patch_tokens_and_trains_the_query():
    run = pixel_rollout("map")
    model, storage, encoder, first_obs, next_obs = run.model, run.storage, run.encoder, run.first_obs, run.next_obs
    assert set(storage.obs) == {"tokens", "proprio"}
    expected = torch.as_tensor(encoder.encode_tokens(first_obs.image)[:, 1:])  # the patch tokens, CLS left out
    torch.testing.assert_close(storage.obs["tokens"][0], expected)
    assert model.token_pooling is not None
    # The graph sends the tokens in half precision (TokenBatch): the policy acts the same on them, to well within
    # what an action's [-1, 1] range and a joint's speed limit could tell apart.
    # (A fresh actor's head is scaled by 0.01; a gain of 1 makes actions of a trained policy's size.)
    half = {**next_obs, "tokens": next_obs["tokens"].half().float()}
    acting = copy.deepcopy(model)
    torch.nn.init.orthogonal_(acting.actor[-1].weight, gain=1.0)
    with torch.no_grad():
        actions = acting.act_deterministic(next_obs)
        assert actions.abs().max() > 0.05
        torch.testing.assert_close(acting.act_deterministic(half), actions, rtol=0, atol=1e-3)
        torch.testing.assert_close(acting.value(half), acting.value(next_obs), rtol=1e-3, atol=1e-3)
    query = model.token_pooling.query.detach().clone()
    batch = storage.batch(model.value(next_obs).detach(), PPOConfig())
    PPO(model, PPOConfig(num_minibatches=2)).update(batch)
    assert not torch.equal(model.token_pooling.query.detach(), query)


def test_asymmetric_critic_reads_the_oracle_state_and_the_actor_pixels_only(tmp_path):
    """The critic's oracle state comes with every stored sample; the state decoder learns it back from the
    actor's own input encoding (the auxiliary loss), and neither is needed to act."""
    run = pixel_rollout(asymmetric_critic=True, state_decoder=True)
    model, spec, storage, first_obs, next_obs = run.model, run.spec, run.storage, run.first_obs, run.next_obs
    assert set(storage.obs) == {"embedding", "proprio", "state"}
    torch.testing.assert_close(storage.obs["state"][0], torch.as_tensor(first_obs.state))
    assert model.critic[0].in_features == run.state_dim
    # The value follows the state alone; the actor, all that a deployed policy runs, needs no state.
    other_pixels = {**next_obs, "embedding": torch.randn_like(next_obs["embedding"])}
    torch.testing.assert_close(model.value(other_pixels), model.value(next_obs))
    assert not torch.equal(model.value({**next_obs, "state": next_obs["state"] + 1.0}), model.value(next_obs))
    actor_obs = {key: next_obs[key] for key in spec.actor_obs_shapes}
    assert model.act_deterministic(actor_obs).shape == (2, run.action_dim)
    with pytest.raises(KeyError, match="state"):
        model.value(actor_obs)
    ppo = PPO(model, PPOConfig(num_iterations=10, num_minibatches=2, lr_schedule="constant"))
    critic_weight = model.critic[0].weight.detach().clone()
    batch = storage.batch(model.value(next_obs).detach(), PPOConfig())
    state_losses = [ppo.update(batch)["losses/state_prediction"] for _ in range(5)]
    assert not torch.equal(model.critic[0].weight.detach(), critic_weight)
    assert state_losses[-1] < 0.5 * state_losses[0], state_losses
    save_checkpoint(tmp_path / "ckpt", ppo, {})
    restored = load_policy(tmp_path / "ckpt")
    assert restored.spec == spec
    torch.testing.assert_close(restored.value(next_obs), model.value(next_obs))
    with pytest.raises(ValueError, match="critic_state_dim"):
        ActorCriticSpec("oracle", 3, state_dim=6, critic_state_dim=6)
    with pytest.raises(ValueError, match="state_decoder"):
        ActorCriticSpec("pixels", 3, embed_dim=8, proprio_dim=4, state_decoder=True)
    with pytest.raises(SystemExit, match="asymmetric_critic"):
        main(["--obs-kind", "oracle", "--asymmetric-critic"])
    with pytest.raises(SystemExit, match="predict_state needs asymmetric_critic"):
        main(["--predict-state"])
