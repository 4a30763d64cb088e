"""The pre-trained vision model benchmark's parts: attentive pooling, the token cache, behaviour cloning on real
demonstrations, and the closed-loop evaluation (real PyBullet, real MCAP bags)."""

import json

import numpy as np
import pytest
import torch

from learner.benchmark.bc import BCConfig, BCData, BCPolicy, PolicyShape, history_index, train_bc
from learner.benchmark.closed_loop import ClosedLoopEvaluator, EvalSettings, wilson_interval
from learner.benchmark.demos import DemoSpec, ensure_demos, load_demos
from learner.benchmark.features import (
    NamedEncoder,
    bag_digest,
    cached_tokens,
    encoder_hash,
    encoder_name,
    load_named_encoder,
)
from learner.rl.evaluate import evaluate
from learner.vision.pooling import AttentivePooling, TokenPooling
from sim import EnvConfig, make_vec_env


def test_map_is_multihead_attention_with_one_learned_query():
    torch.manual_seed(0)
    pool = AttentivePooling(48, 4)
    with torch.no_grad():  # non-zero biases, so that the folded key bias and the commuted value bias are tested
        pool.in_proj_bias.normal_()
        pool.out_proj.bias.normal_()
    reference = torch.nn.MultiheadAttention(48, 4, batch_first=True)
    reference.load_state_dict(
        {
            "in_proj_weight": pool.in_proj_weight,
            "in_proj_bias": pool.in_proj_bias,
            "out_proj.weight": pool.out_proj.weight,
            "out_proj.bias": pool.out_proj.bias,
        }
    )
    tokens = torch.randn(5, 16, 48)
    expected, weights = reference(pool.query.expand(5, -1, -1), tokens, tokens, average_attn_weights=False)
    torch.testing.assert_close(pool(tokens), expected[:, 0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(pool.attention(tokens), weights[:, :, 0], atol=1e-6, rtol=1e-5)


def test_map_shapes_weights_and_permutation_invariance():
    torch.manual_seed(1)
    pooling = TokenPooling("map", 32, 4)
    tokens = torch.randn(3, 1 + 9, 32)
    out = pooling(tokens)
    assert out.shape == (3, 32)
    assert pooling.map is not None
    weights = pooling.map.attention(tokens[:, 1:])
    assert weights.shape == (3, 4, 9)
    torch.testing.assert_close(weights.sum(-1), torch.ones(3, 4))
    permuted = torch.cat([tokens[:, :1], tokens[:, 1:][:, torch.randperm(9)]], dim=1)
    torch.testing.assert_close(pooling(permuted), out, atol=1e-5, rtol=1e-5)
    # The CLS token (row 0) is not attended: changing it changes nothing.
    changed = tokens.clone()
    changed[:, 0] += 10
    torch.testing.assert_close(pooling(changed), out)
    # What train_bc pools: the patch tokens kept apart, contiguous.
    torch.testing.assert_close(pooling.pool_patches(tokens[:, 1:].contiguous()), out)
    with pytest.raises(ValueError, match="pool_patches is MAP's"):
        TokenPooling("mean", 32, 4).pool_patches(tokens[:, 1:])
    assert torch.equal(TokenPooling("cls", 32, 4)(tokens), tokens[:, 0])
    torch.testing.assert_close(TokenPooling("mean", 32, 4)(tokens), tokens[:, 1:].mean(1))
    with pytest.raises(ValueError, match="pooling must be one of"):
        TokenPooling("max", 32, 4)


@pytest.fixture(scope="module")
def reach_demos(tmp_path_factory):
    """Three successful FrankaReach expert episodes, recorded to MCAP and read back."""
    root = tmp_path_factory.mktemp("demos")
    bag_dir = ensure_demos(DemoSpec("FrankaReach", successes=3, max_attempts=6), root, log=lambda s: None)
    return bag_dir, load_demos(bag_dir)


def test_demos_are_the_successful_episodes_of_the_bag(reach_demos):
    bag_dir, demos = reach_demos
    summary = json.loads((bag_dir.parent / "FrankaReach.json").read_text())
    assert summary["successes"] == 3 and summary["episodes"] == demos.attempts >= 3
    assert len(demos.episode_lengths) == 3 and sum(demos.episode_lengths) == len(demos.frames) == len(demos.actions)
    assert demos.frames.shape[1:] == (64, 64, 3) and demos.frames.dtype == np.uint8
    assert demos.actions.shape[1] == 9 and np.abs(demos.actions).max() <= 1.0
    # Asking again for the same demonstrations records nothing.
    before = bag_digest(bag_dir)
    assert ensure_demos(DemoSpec("FrankaReach", successes=3, max_attempts=6), bag_dir.parent) == bag_dir
    assert bag_digest(bag_dir) == before


class CountingEncoder(NamedEncoder):
    """A real named encoder that counts the frames it encodes."""

    def __init__(self, named: NamedEncoder):
        super().__init__(named.name, named.encoder, named.sha256)
        self.frames = 0
        inner = named.encoder.encode_tokens

        def encode_tokens(images):
            self.frames += len(images)
            return inner(images)

        self.encoder.encode_tokens = encode_tokens  # type: ignore[method-assign]


def test_token_cache_round_trip_and_invalidation(tmp_path, reach_demos):
    _, demos = reach_demos
    frames = demos.frames[:20]
    default = CountingEncoder(load_named_encoder("default"))
    first = cached_tokens(tmp_path, default, "FrankaReach", frames, "demos-a", log=lambda s: None)
    assert first.shape == (20, 65, 192) and first.dtype == torch.float16 and default.frames == 20
    again = cached_tokens(tmp_path, default, "FrankaReach", frames, "demos-a", log=lambda s: None)
    assert torch.equal(first, again) and default.frames == 20  # read back, not encoded
    np.testing.assert_allclose(first.float().numpy(), default.encoder.encode_tokens(frames), atol=2e-2, rtol=2e-3)
    default.frames = 0
    cached_tokens(tmp_path, default, "FrankaReach", frames, "demos-b", log=lambda s: None)
    assert default.frames == 20  # other demonstrations: encoded again
    # Changed weights under the same name: another hash, another entry.
    with torch.no_grad():
        next(default.encoder.vit.blocks.parameters()).add_(0.01)
    changed = CountingEncoder(NamedEncoder("default", default.encoder, encoder_hash(default.encoder.vit)))
    assert changed.sha256 != default.sha256
    tokens = cached_tokens(tmp_path, changed, "FrankaReach", frames, "demos-a", log=lambda s: None)
    assert changed.frames == 20 and not torch.equal(tokens, first)
    assert len(list(tmp_path.glob("default-*"))) == 2


def test_bc_on_real_demonstrations_improves_held_out_error(reach_demos):
    _, demos = reach_demos
    named = load_named_encoder("default")
    tokens = torch.from_numpy(named.encoder.encode_tokens(demos.frames)).half()
    actions = torch.from_numpy(demos.actions)
    split = demos.episode_lengths[0] + demos.episode_lengths[1]  # the third episode is held out
    shape = PolicyShape("map", 192, 9, 0, (512, 256, 128), 4)
    torch.manual_seed(0)  # the initialisation: else it depends on which tests ran before in the process
    policy = BCPolicy(shape, named.encoder.final_norm_state())

    def held_out_error() -> float:
        with torch.no_grad():
            return float(torch.nn.functional.mse_loss(policy(tokens[split:].float()), actions[split:]))

    before = held_out_error()
    trained = train_bc(
        policy,
        BCData(tokens[:split], actions[:split]),
        BCConfig(steps=300),
        [150, 300],
        lambda step, p: 0.0,
        seed=0,
        log=lambda s: None,
    )
    assert [c["step"] for c in trained["curve"]] == [150, 300]
    assert trained["curve"][1]["loss"] < trained["curve"][0]["loss"]
    assert held_out_error() < 0.5 * before


def test_closed_loop_evaluation_counts_as_the_rl_evaluation(reach_demos):
    _, demos = reach_demos
    named = load_named_encoder("default")
    policy = BCPolicy(PolicyShape("cls", 192, 9, 0, (32,), 4), named.encoder.final_norm_state()).eval()
    settings = EvalSettings(episodes=1, num_workers=1, end_on_success=False, seed=5)
    evaluator = ClosedLoopEvaluator("FrankaReach", named.encoder, settings)
    try:
        first, second = evaluator(policy), evaluator(policy)
    finally:
        evaluator.close()
    env = make_vec_env(EnvConfig(task="FrankaReach", num_envs=1, image_size=64, seed=5))
    try:
        expected = evaluate(env, evaluator.policy_fn(policy), 1, pass_active=True)
    finally:
        env.close()
    assert first == second == expected  # re-seeded: the same episodes every time, counted by learner.rl.evaluate
    assert first.num_episodes == 1 and first.env_steps == first.mean_length


def test_history_rows_and_fusion():
    assert history_index([3, 2], 3).tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 2], [3, 3, 3], [3, 3, 4]]
    torch.manual_seed(0)
    policy = BCPolicy(PolicyShape("mean", 8, 2, 3, (16,), 4, history=3))
    assert policy.mlp[0].in_features == 3 * 8 + 3
    frames = torch.randn(5, 3, 8)  # oldest first
    fused = policy.fuse(frames)
    expected = torch.cat([frames[:, 2], frames[:, 2] - frames[:, 1], frames[:, 1] - frames[:, 0]], dim=1)
    torch.testing.assert_close(fused, expected)
    tokens, proprio = torch.randn(5, 3, 1 + 4, 8), torch.randn(5, 3)
    per_frame = policy.features(tokens.flatten(0, 1)).view(5, 3, 8)
    torch.testing.assert_close(policy(tokens, proprio), policy.head(policy.fuse(per_frame), proprio))
    with pytest.raises(ValueError, match="fuses 3 frames"):
        policy(tokens[:, :2], proprio)
    data = BCData(torch.randn(5, 5, 8).half(), torch.randn(5, 2), torch.randn(5, 3), history_index([3, 2], 3))
    trained = train_bc(policy, data, BCConfig(steps=4, batch_size=4), [4], lambda step, p: 0.5, 0, lambda s: None)
    assert trained["best_step"] == 4
    with pytest.raises(ValueError, match="history has 1"):
        train_bc(policy, BCData(data.tokens, data.actions, data.proprio), BCConfig(steps=1), [1], lambda *_: 0.0, 0)


def test_closed_loop_evaluation_keeps_each_envs_frames():
    named = load_named_encoder("default")
    shape = PolicyShape("cls", 192, 9, 9, (32,), 4, history=3)
    policy = BCPolicy(shape, named.encoder.final_norm_state()).eval()
    settings = EvalSettings(episodes=2, num_workers=1, end_on_success=False, seed=5)
    evaluator = ClosedLoopEvaluator("FrankaReach", named.encoder, settings)
    env = evaluator.env
    try:
        act = evaluator.policy_fn(policy)
        obs = env.reset()
        first = act(obs, np.array([True, True]))
        # At an episode's start the first frame stands in for the two before it.
        tokens = torch.from_numpy(named.encoder.encode_tokens(obs.image))
        proprio = torch.from_numpy(obs.joint_position.astype(np.float32))
        with torch.inference_mode():
            repeated = policy(tokens[:, None].repeat(1, 3, 1, 1), proprio).numpy()
        np.testing.assert_allclose(first, repeated, rtol=1e-5, atol=1e-6)
        obs, *_ = env.step(first)
        second = act(obs, np.array([False, True]))  # env 0 is done: its row stays zero
        assert not second[0].any() and second[1].any()
    finally:
        evaluator.close()


def test_presets_set_the_protocol_and_flags_still_win():
    from learner.benchmark.pvm import PVMBenchConfig, parse_command

    cfg = parse_command(["--preset", "cortexbench"]).config
    assert (cfg.render_size, cfg.eval_every, cfg.bc.proprio, cfg.bc.history) == (256, 1000, True, 3)
    assert cfg.protocol()["render_size"] == 256 and cfg.protocol()["bc"]["history"] == 3
    cfg = parse_command(["--preset", "revisit", "--eval-every", "4000"]).config
    assert (cfg.render_size, cfg.eval_every, cfg.bc.proprio, cfg.bc.history) == (224, 4000, False, 1)
    # Runs stored before these settings existed still count: the defaults leave the protocol as it was.
    default = PVMBenchConfig().protocol()
    assert "render_size" not in default and "history" not in default["bc"]


def test_encoder_names_tell_pretraining_runs_apart():
    assert encoder_name("slotmim") == "slotmim"
    assert encoder_name("weights/vc1_tiny.pth") == "vc1_tiny"
    assert encoder_name("runs/pretrain-data/mae-sim/encoder.safetensors") == "mae-sim"
    assert encoder_name("runs/pretrain-data/slotmim-real/checkpoint.safetensors") == "slotmim-real"


def test_wilson_interval():
    assert wilson_interval(0, 25)[0] == 0.0 and 0.1 < wilson_interval(0, 25)[1] < 0.2
    low, high = wilson_interval(20, 25)
    assert low < 0.8 < high and high < 1.0
    with pytest.raises(ValueError, match="n > 0"):
        wilson_interval(0, 0)


def test_the_table_command_writes_its_files_and_resumes(tmp_path):
    from learner.benchmark.pvm import main

    argv = "--tasks FrankaReach --encoders random --poolings map --seeds 0 --demos 1 --steps 40 "
    argv += f"--eval-every 20 --episodes 1 --workers 1 --out {tmp_path}"
    main(argv.split())
    results = json.loads((tmp_path / "results.json").read_text())
    assert len(results["runs"]) == 1 and results["this_invocation"]["runs"] == 1
    for run in results["runs"]:
        assert [c["step"] for c in run["curve"]] == [20, 40] and run["demonstrations"]["episodes"] == 1
        assert 0 <= run["best_ci95"][0] <= run["best_success"] <= run["best_ci95"][1] <= 1
    table = (tmp_path / "table.md").read_text()
    assert "| FrankaReach |" in table and "random map" in table
    assert (tmp_path / "success.png").stat().st_size > 0 and (tmp_path / "curves" / "FrankaReach.png").is_file()
    main(argv.split())  # everything finished: nothing runs again
    assert json.loads((tmp_path / "results.json").read_text())["this_invocation"]["runs"] == 0
    main([*argv.split(), "--seeds", "0,1", "--report-only"])  # a look at a larger table: seed 1 stays pending
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["this_invocation"] == {"runs": 0, "pending": 1} and len(results["runs"]) == 1
    assert not (tmp_path / "cells" / "FrankaReach" / "random" / "map" / "seed1.json").exists()


def test_the_table_in_two_jobs_makes_every_run_once_and_any_worker_count_resumes_it(tmp_path):
    from learner.benchmark.pvm import main

    argv = "--tasks FrankaReach --encoders random --poolings map --seeds 0,1 --demos 1 --steps 40 "
    argv += f"--eval-every 20 --episodes 1 --out {tmp_path}"
    main([*argv.split(), "--workers", "1", "--jobs", "2"])
    results = json.loads((tmp_path / "results.json").read_text())
    assert sorted(r["cell"]["seed"] for r in results["runs"]) == [0, 1]
    claimed = sorted(p.name for p in (tmp_path / "claims").rglob("seed*"))
    assert claimed == ["seed0", "seed1"]  # each run claimed by one job
    invocation = results["this_invocation"]
    assert invocation["runs"] == 2 and invocation["jobs"] == 2
    # both jobs' costs reach the parent: two runs of 40 steps with 2 evaluations each
    assert invocation["seconds_by_phase"]["bc"] > 0 and invocation["seconds_by_phase"]["evaluation"] > 0
    assert "(2) |" in (tmp_path / "table.md").read_text()  # both seeds in the one cell
    assert (tmp_path / "curves" / "FrankaReach.png").stat().st_size > 0  # two lines of one colour
    assert not list(tmp_path.rglob(".*.png")) and not list(tmp_path.glob(".*.json"))  # no file left half-replaced
    main([*argv.split(), "--workers", "2"])  # the sim worker count is not part of the protocol
    assert json.loads((tmp_path / "results.json").read_text())["this_invocation"]["runs"] == 0
