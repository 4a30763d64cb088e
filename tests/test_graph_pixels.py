"""The pixel graph in real processes: two sim nodes render, one encoder node embeds both sim nodes' images
(random frozen ViT), actors pair each EnvStep with the embedding of the same step, the learner trains. With a
token pooling the encoder node sends the patch tokens instead, and the policy pools them itself."""

import json

import pytest
from ros_helpers import start_supervisor, wait_exit
from test_graph import diagnostics, rows, small_graph


@pytest.mark.parametrize(
    ("asymmetric_critic", "pooling"),
    [(False, "embedding"), (True, "map")],
    ids=["mvp-critic-embedding", "asymmetric-critic-map-over-tokens"],
)
def test_pixel_graph_pairs_frames_and_trains(tmp_path, asymmetric_critic, pooling):
    run_dir = tmp_path / "run"
    config = small_graph(
        tmp_path,
        total_steps=96,
        obs_kind="pixels",
        image_size=32,
        encoder="random",
        envs_per_sim_node=2,
        recorder=False,
        asymmetric_critic=asymmetric_critic,
        pooling=pooling,
    )
    data = json.loads(config.read_text())
    data["learner"].update(samples_per_update=32, eval_episodes=0)  # one 8-step chunk of each actor
    data["parameters"]["actor"]["chunks_per_version"] = 1
    data["parameters"]["encoder"] = {"diagnostics_period_s": 1.0}
    config.write_text(json.dumps(data))
    output = wait_exit(start_supervisor(config, run_dir), timeout=240)
    assert "exit learner returncode=0" in output, output

    assert [r["version"] for r in rows(run_dir)] == [1, 2, 3]
    encoder = diagnostics(run_dir, "encoder")
    assert encoder["counters/images_encoded"] >= 2 * 2 * 8 * 3  # every step of both sim nodes, at least
    assert encoder["batch_images/max"] <= 4
    for k in range(2):
        sim = diagnostics(run_dir, f"sim{k}_sim")
        actor = diagnostics(run_dir, f"actor{k}")
        assert sim["counters/actions_applied"] >= 24 and sim.get("counters/action_mismatches", 0) == 0
        # A step the sim node re-sent (it waited for the first policy) is embedded twice; the frame that comes
        # after the actor acted on the step is dropped as stale, never acted on.
        assert actor.get("counters/stale_frames", 0) <= sim.get("counters/steps_resent", 0)
        assert actor.get("counters/encoder_mismatches", 0) == 0
        assert actor["counters/chunks_sent"] >= 3
    # An asymmetric critic's oracle state travels with every step and chunk: the sim nodes send it, the actors
    # book it, and the learner's policy reads it (a chunk without it would be counted malformed).
    spec = json.loads(sorted((run_dir / "checkpoints").glob("iter_*.json"))[-1].read_text())["actor_critic"]
    assert spec["critic_state_dim"] == (27 if asymmetric_critic else 0)
    # A map policy's observation is the 64 patch tokens (64 px images, 8 px patches) the encoder node sent in
    # half precision, and its chunks carry them: a chunk or frame of another shape would be counted malformed.
    assert (spec["pooling"], spec["num_tokens"]) == (pooling, 64 if pooling == "map" else 0)
    assert "dropped malformed message" not in output, output
