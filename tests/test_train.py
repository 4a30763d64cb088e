"""The trainer end to end on real PyBullet FrankaReach, and its command line."""
import csv
import json
import math

import pytest
import torch

from learner.actor_critic import ActorCritic, ActorCriticSpec
from learner.checkpoint import load_policy
from learner.encoder import load_encoder
from learner.evaluate import main as evaluate_main
from learner.metrics import read_metrics
from learner.ppo import PPO, PPOConfig
from learner.rollout import RolloutStorage
from learner.train import EpisodeWindow, PolicyObservation, build_parser, collect_rollout, main, make_sim_env

REQUIRED_METRICS = ("charts/episodic_return", "charts/success_rate", "charts/SPS", "losses/approx_kl",
                    "losses/clip_fraction", "losses/value_loss", "losses/explained_variance")


def test_trainer_runs_frankareach_and_writes_its_records(tmp_path, capsys):
    run_dir = tmp_path / "run"
    main(["--num-envs", "4", "--num-workers", "2", "--horizon", "8", "--total-steps", "64", "--eval-envs", "2",
          "--eval-episodes", "2", "--eval-every", "2", "--checkpoint-every", "1", "--num-minibatches", "2",
          "--run-dir", str(run_dir)])
    out = capsys.readouterr().out
    assert "[train] iter 2/2 | steps 64/64" in out and "steps/s" in out and "ETA" in out and "success" in out

    rows = read_metrics(run_dir / "metrics.jsonl")
    assert [r["iteration"] for r in rows] == [1, 2]
    for key in REQUIRED_METRICS:
        assert key in rows[0], key
    assert rows[0]["eval/success_rate"] is None and 0.0 <= rows[1]["eval/success_rate"] <= 1.0
    with (run_dir / "metrics.csv").open() as f:
        csv_rows = list(csv.DictReader(f))
    assert len(csv_rows) == 2 and float(csv_rows[1]["global_step"]) == 64
    assert csv_rows[0]["eval/success_rate"] == "" and float(csv_rows[1]["eval/success_rate"]) >= 0.0

    assert (run_dir / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((run_dir / "eval.json").read_text())["final (deterministic)"]
    assert summary["task"] == "FrankaReach" and summary["env_steps"] == 64 and summary["episodes"] == 2
    assert summary["mean_length"] > 0 and 0.0 <= summary["success_rate"] <= 1.0
    assert "| final (deterministic) | FrankaReach |" in (run_dir / "eval.md").read_text()

    config = json.loads((run_dir / "config.json").read_text())
    assert config["ppo"]["num_iterations"] == 2 and config["ppo"]["value_coef"] == 2.0
    policy = load_policy(run_dir / "checkpoints" / "iter_000002")
    assert policy.spec.state_dim == 27 and policy.spec.action_dim == 9
    evaluate_main([str(run_dir / "checkpoints" / "iter_000002"), "--episodes", "2", "--num-envs", "2",
                   "--num-workers", "1"])
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["task"] == "FrankaReach" and result["num_episodes"] == 2 and 0.0 <= result["success_rate"] <= 1.0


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
        model = ActorCritic(ActorCriticSpec("pixels", env.action_dim, embed_dim=encoder.embed_dim,
                                            proprio_dim=env.proprio_dim))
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
    batch = storage.batch(model.value(next_obs).detach(), 0.99, 0.95, bootstrap_on_timeout=False)
    metrics = PPO(model, PPOConfig(num_minibatches=2)).update(batch)
    assert math.isfinite(metrics["losses/value_loss"])
    assert not torch.equal(model.embedding_norm.weight.detach(), encoder.final_norm_state()["weight"])
