"""Interface package and conversions: round trips, clear errors, speed sanity, signed weights."""

import os
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from rollouts import random_rollout

from msgs_py.image import image_from_cdr, numpy_to_image
from msgs_py.image_codec import image_to_numpy, image_to_rgb
from msgs_py.joints import joint_arrays, joint_state_msg
from msgs_py.metrics import metrics_msg, read_metrics
from msgs_py.rollout import Rollout, read_rollout, rollout_msg
from msgs_py.steps import (
    EnvStepArrays,
    action_batch_msg,
    embedding_batch_msg,
    embedding_msg,
    env_step_msg,
    image_batch_msg,
    read_action_batch,
    read_embedding,
    read_embedding_batch,
    read_env_step,
    read_image_batch,
    read_token_batch,
    token_batch_msg,
)
from msgs_py.weights import WeightsRejected, pack_weights, verify_weights
from msgs_py.weights_key import (
    KEY_ENV,
    KEY_FILE_ENV,
    RUN_ID_ENV,
    load_weights_key,
    new_weights_key,
    write_key_file,
)

rng = np.random.default_rng(0)


def test_interfaces_import_without_sourcing():
    env = {"PATH": "/usr/bin:/bin", "HOME": os.environ.get("HOME", "/tmp")}
    code = "import precontrol_interfaces.msg as m; print(sorted(n for n in dir(m) if n[0].isupper()))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(
        sorted(
            [
                "ActionBatch",
                "Embedding",
                "EmbeddingBatch",
                "EnvStep",
                "ImageBatch",
                "PolicyWeights",
                "RolloutChunk",
                "TokenBatch",
                "TrainingMetrics",
            ]
        )
    )


def roundtrip(msg):
    """Serialise and deserialise as DDS does, so receive paths see what a subscriber sees."""
    from rclpy.serialization import deserialize_message, serialize_message

    return deserialize_message(serialize_message(msg), type(msg))


@pytest.mark.parametrize("encoding,shape", [("rgb8", (48, 64, 3)), ("bgr8", (48, 64, 3)), ("mono8", (48, 64))])
def test_image_round_trip(encoding, shape):
    pixels = rng.integers(0, 256, shape, dtype=np.uint8)
    msg = roundtrip(numpy_to_image(pixels, encoding))
    assert (msg.height, msg.width, msg.encoding) == (48, 64, encoding)
    np.testing.assert_array_equal(image_to_numpy(msg), pixels)


def test_image_to_rgb_converts_bgr_and_mono():
    rgb = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
    np.testing.assert_array_equal(image_to_rgb(numpy_to_image(rgb[:, :, ::-1].copy(), "bgr8")), rgb)
    mono = rgb[:, :, 0].copy()
    np.testing.assert_array_equal(image_to_rgb(numpy_to_image(mono, "mono8")), np.stack([mono] * 3, axis=2))


def test_image_with_row_padding():
    pixels = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    msg = numpy_to_image(pixels)
    padded = np.zeros((5, 32), dtype=np.uint8)
    padded[:, :21] = pixels.reshape(5, 21)
    msg.step, msg.data = 32, padded.tobytes()
    np.testing.assert_array_equal(image_to_numpy(roundtrip(msg)), pixels)


def test_image_errors_say_why():
    with pytest.raises(ValueError, match="unsupported encoding"):
        numpy_to_image(np.zeros((4, 4, 3), np.uint8), "rgba8")
    with pytest.raises(ValueError, match="uint8"):
        numpy_to_image(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        numpy_to_image(np.zeros((4, 4, 4), np.uint8))
    msg = numpy_to_image(np.zeros((4, 4, 3), np.uint8))
    msg.data = bytes(47)
    with pytest.raises(ValueError, match="47 bytes"):
        image_to_numpy(msg)
    msg = numpy_to_image(np.zeros((4, 4, 3), np.uint8))
    msg.step = 5
    with pytest.raises(ValueError, match="shorter than a row"):
        image_to_numpy(msg)
    msg.encoding = "16UC1"
    with pytest.raises(ValueError, match="unsupported encoding"):
        image_to_numpy(msg)


@pytest.mark.parametrize("frame_id", ["", "cam", "camera_color_optical_frame"])  # each string padding
def test_image_read_in_place_from_cdr_bytes(frame_id):
    """What the policy node's raw subscription reads: rclpy's serialisation of an Image, with row padding, gives
    the same header, encoding and pixels as rclpy's own conversion, viewed in the bytes without a copy."""
    from rclpy.serialization import serialize_message

    pixels = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    msg = numpy_to_image(pixels, "bgr8")
    padded = np.zeros((5, 32), dtype=np.uint8)
    padded[:, :21] = pixels.reshape(5, 21)
    msg.step, msg.data = 32, padded.tobytes()
    msg.header.frame_id, msg.header.stamp.sec, msg.header.stamp.nanosec = frame_id, 1765800000, 123456789
    data = serialize_message(msg)
    read = image_from_cdr(data)
    assert read.header == msg.header and (read.height, read.width, read.encoding, read.step) == (5, 7, "bgr8", 32)
    view = image_to_numpy(read)
    np.testing.assert_array_equal(view, pixels)
    assert np.shares_memory(view, np.frombuffer(data, np.uint8))


def test_image_from_cdr_refuses_malformed_bytes():
    from rclpy.serialization import serialize_message

    data = serialize_message(numpy_to_image(np.zeros((4, 4, 3), np.uint8)))
    with pytest.raises(ValueError, match="truncated in data"):
        image_from_cdr(data[:-1])
    with pytest.raises(ValueError, match="truncated at height"):
        image_from_cdr(data[:22])
    with pytest.raises(ValueError, match="not a CDR-encoded message"):
        image_from_cdr(b"\x7f" + data[1:])
    short = numpy_to_image(np.zeros((4, 4, 3), np.uint8))
    short.data = bytes(47)
    with pytest.raises(ValueError, match="47 bytes"):  # well-formed CDR of an inconsistent Image
        image_to_numpy(image_from_cdr(serialize_message(short)))


def test_image_conversion_is_fast():
    pixels = rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
    numpy_to_image(pixels)
    seconds = []
    for _ in range(100):
        start = time.perf_counter()
        back = image_to_numpy(numpy_to_image(pixels))
        seconds.append(time.perf_counter() - start)
    assert back.shape == pixels.shape
    # The median: a stall of this shared machine (up to 0.3 s measured) would dominate a mean of 100.
    per_round_trip = float(np.median(seconds))
    assert per_round_trip < 0.5e-3, f"224x224 rgb8 round trip took {per_round_trip * 1e6:.0f} us (median)"


def test_joint_state_by_name():
    names = ["j1", "j2", "j3"]
    msg = roundtrip(joint_state_msg(names, np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0])))
    position, velocity = joint_arrays(msg, ["j3", "j1"])
    np.testing.assert_array_equal(position, [0.3, 0.1])
    np.testing.assert_array_equal(velocity, [3.0, 1.0])
    assert joint_arrays(roundtrip(joint_state_msg(names, np.zeros(3))), names)[1] is None
    with pytest.raises(ValueError, match=r"lacks joints \['j4'\]"):
        joint_arrays(msg, ["j1", "j4"])
    with pytest.raises(ValueError, match="2 values for 3 names"):
        joint_state_msg(names, np.zeros(2))


def make_env_step(n=4, p=9, s=0):
    return EnvStepArrays(
        sequence=17,
        reward=rng.standard_normal(n).astype(np.float32),
        done=rng.random(n) < 0.5,
        timeout=rng.random(n) < 0.5,
        success=rng.random(n) < 0.5,
        proprio=rng.standard_normal((n, p)).astype(np.float32),
        state=rng.standard_normal((n, s)).astype(np.float32),
        episode_return=rng.standard_normal(n).astype(np.float32),
        episode_length=rng.integers(0, 500, n).astype(np.uint32),
        episode_success=rng.random(n) < 0.5,
    )


@pytest.mark.parametrize("state_dim", [0, 5])
def test_env_step_round_trip(state_dim):
    step = make_env_step(s=state_dim)
    back = read_env_step(roundtrip(env_step_msg(step)))
    for name, value in vars(step).items():
        np.testing.assert_array_equal(getattr(back, name), value, err_msg=name)


def test_env_step_rejects_wrong_lengths():
    msg = env_step_msg(make_env_step())
    msg.num_envs = 5
    with pytest.raises(ValueError, match="EnvStep reward: 4 values, expected 5"):
        read_env_step(msg)
    step = make_env_step()
    step.done = step.done[:3]
    with pytest.raises(ValueError, match="EnvStep done"):
        env_step_msg(step)


def test_image_batch_round_trip():
    images = rng.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    msg = roundtrip(image_batch_msg(5, images))
    assert msg.sequence == 5 and len(msg.images) == 3
    np.testing.assert_array_equal(read_image_batch(msg), images)


def test_embeddings_and_actions_round_trip():
    embeddings = rng.standard_normal((4, 384)).astype(np.float32)
    msg = roundtrip(embedding_batch_msg(9, embeddings, "mae-vit-s"))
    assert (msg.sequence, msg.encoder) == (9, "mae-vit-s")
    np.testing.assert_array_equal(read_embedding_batch(msg), embeddings)
    one = roundtrip(embedding_msg(9, 2, embeddings[2], "mae-vit-s"))
    assert one.env_id == 2
    np.testing.assert_array_equal(read_embedding(one), embeddings[2])
    actions = rng.uniform(-1, 1, (4, 7)).astype(np.float32)
    msg = roundtrip(action_batch_msg(9, 3, actions))
    assert (msg.sequence, msg.policy_version) == (9, 3)
    np.testing.assert_array_equal(read_action_batch(msg), actions)
    actions[1, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        read_action_batch(action_batch_msg(9, 3, actions))


def test_rollout_round_trip():
    rollout = random_rollout(
        rng, steps=6, envs=4, obs_dims={"embedding": 32, "proprio": 9}, action_dim=7, episodes=3, policy_version=12
    )
    back = read_rollout(roundtrip(rollout_msg(rollout)))
    for name, value in vars(rollout).items():
        if isinstance(value, dict):
            assert list(getattr(back, name)) == list(value)
            for key in value:
                np.testing.assert_array_equal(getattr(back, name)[key], value[key], err_msg=f"{name}[{key}]")
        else:
            np.testing.assert_array_equal(getattr(back, name), value, err_msg=name)
    rollout.values = rollout.values[:-1]
    with pytest.raises(ValueError, match="rollout values has shape"):
        rollout_msg(rollout)


def test_token_batch_travels_in_half_precision():
    """Patch tokens (N, L, D) go as IEEE half precision, half the bytes of float32, and come back as float32
    within half precision's rounding; a token half precision cannot hold is refused when sending, and a
    non-finite or out-of-bounds one, or another size, when reading."""
    tokens = (3 * rng.standard_normal((3, 16, 24))).astype(np.float32)
    msg = roundtrip(token_batch_msg(7, tokens, "mae-vit-t"))
    assert (msg.sequence, msg.encoder, msg.num_envs, msg.num_tokens, msg.dim) == (7, "mae-vit-t", 3, 16, 24)
    assert len(msg.data) == tokens.size  # one uint16 per value
    back = read_token_batch(msg, num_envs=3, num_tokens=16, dim=24)
    assert back.dtype == np.float32 and back.shape == tokens.shape
    np.testing.assert_allclose(back, tokens, rtol=2**-11, atol=2**-24)
    np.testing.assert_array_equal(back, tokens.astype(np.float16).astype(np.float32))
    with pytest.raises(ValueError, match="TokenBatch num_tokens is 16, expected 64"):
        read_token_batch(msg, num_tokens=64)
    with pytest.raises(ValueError, match="TokenBatch dim is 24, expected 192"):
        read_token_batch(msg, dim=192)
    with pytest.raises(ValueError, match="needs shape"):
        token_batch_msg(7, tokens[0], "mae-vit-t")
    tokens[1, 2, 3] = 1e5
    with pytest.raises(ValueError, match="1 values beyond half precision"):
        token_batch_msg(7, tokens, "mae-vit-t")
    for bad in (np.inf, np.nan):
        half = np.zeros((1, 2, 2), np.float16)
        half[0, 1, 0] = bad
        poisoned = token_batch_msg(7, np.zeros((1, 2, 2), np.float32), "mae-vit-t")
        poisoned.data = half.view(np.uint16).ravel().tolist()
        with pytest.raises(ValueError, match="TokenBatch data: 1 non-finite"):
            read_token_batch(roundtrip(poisoned))
    poisoned.data = poisoned.data[:-1]
    with pytest.raises(ValueError, match="TokenBatch data: 3 values, expected 4"):
        read_token_batch(roundtrip(poisoned))


def test_a_rollout_of_tokens_comes_back_in_the_policy_shape():
    """Per-sample observations of several dimensions (patch tokens, (L, D)) travel flattened beside the vectors,
    and the reader that knows the policy's shapes gets them back shaped; one that does not gets (T, N, L x D)."""
    shapes = {"tokens": (16, 24), "proprio": (18,)}
    rollout = random_rollout(rng, steps=4, envs=3, obs_dims=shapes, action_dim=9)
    msg = roundtrip(rollout_msg(rollout))
    assert list(msg.obs_dims) == [16 * 24, 18]
    back = read_rollout(msg, obs_shapes=shapes, action_dim=9)
    for key in shapes:
        np.testing.assert_array_equal(back.obs[key], rollout.obs[key], err_msg=key)
        np.testing.assert_array_equal(back.last_obs[key], rollout.last_obs[key], err_msg=key)
    assert read_rollout(msg).obs["tokens"].shape == (4, 3, 16 * 24)
    with pytest.raises(ValueError, match="observations"):
        read_rollout(msg, obs_shapes={"tokens": (16, 12), "proprio": (18,)})


def test_metrics_round_trip():
    values = {"losses/value": 0.5, "charts/fps": 1234.0}
    msg = roundtrip(metrics_msg("learner", 4096, 3, values))
    assert (msg.source, msg.step, msg.version) == ("learner", 4096, 3)
    assert read_metrics(msg) == values


def state_dict():
    return {"actor.0.weight": torch.randn(64, 41), "actor.0.bias": torch.randn(64), "log_std": torch.zeros(7)}


def test_weights_round_trip():
    key, weights = new_weights_key(), state_dict()
    msg = roundtrip(pack_weights(weights, 5, key, {"obs_kind": "pixels", "embed_dim": 32}))
    verified = verify_weights(msg, key, newer_than=4)
    assert verified.version == 5 and verified.config == {"obs_kind": "pixels", "embed_dim": 32}
    assert verified.state_dict.keys() == weights.keys()
    for name in weights:
        torch.testing.assert_close(verified.state_dict[name], weights[name])


def test_weights_rejects_tampering_forgery_and_replay():
    key = new_weights_key()
    good = pack_weights(state_dict(), 5, key, {"obs_kind": "oracle"})

    corrupted = roundtrip(good)
    payload = bytearray(corrupted.payload)
    payload[len(payload) // 2] ^= 0x01
    corrupted.payload = bytes(payload)
    with pytest.raises(WeightsRejected, match="bad signature"):
        verify_weights(corrupted, key)

    relabelled = roundtrip(good)
    relabelled.version = 99
    with pytest.raises(WeightsRejected, match="bad signature"):
        verify_weights(relabelled, key)

    reconfigured = roundtrip(good)
    reconfigured.config = '{"obs_kind": "pixels"}'
    with pytest.raises(WeightsRejected, match="bad signature"):
        verify_weights(reconfigured, key)

    with pytest.raises(WeightsRejected, match="bad signature"):
        verify_weights(pack_weights(state_dict(), 6, new_weights_key()), key)

    with pytest.raises(WeightsRejected, match="not newer than 5"):
        verify_weights(good, key, newer_than=5)

    other_format = roundtrip(good)
    other_format.format = "pickle"
    with pytest.raises(WeightsRejected, match="unsupported format 'pickle'"):
        verify_weights(other_format, key)


def test_weights_key_from_env_and_file(tmp_path):
    key = new_weights_key()
    assert load_weights_key({KEY_ENV: key.hex()}) == key
    write_key_file(tmp_path / "weights.key", key)
    assert (tmp_path / "weights.key").stat().st_mode & 0o777 == 0o600
    assert load_weights_key({KEY_FILE_ENV: str(tmp_path / "weights.key")}) == key
    with pytest.raises(ValueError, match="no weights key"):
        load_weights_key({})
    with pytest.raises(ValueError, match="at least 16"):
        load_weights_key({KEY_ENV: "abcd"})


def test_weights_are_valid_in_their_own_run_only():
    """Two runs sharing one key file sign with different keys: a recorded run's weights, replayed into a new
    run, are refused there; the same run (a restarted node) still accepts them."""
    shared = new_weights_key().hex()
    run_a = load_weights_key({KEY_ENV: shared, RUN_ID_ENV: "run-a"})
    run_b = load_weights_key({KEY_ENV: shared, RUN_ID_ENV: "run-b"})
    recorded = pack_weights({"w": torch.ones(3)}, 7, run_a, {"obs_kind": "oracle"})
    assert verify_weights(recorded, load_weights_key({KEY_ENV: shared, RUN_ID_ENV: "run-a"})).version == 7
    with pytest.raises(WeightsRejected, match="bad signature"):
        verify_weights(recorded, run_b)
    with pytest.raises(WeightsRejected, match="bad signature"):
        verify_weights(recorded, bytes.fromhex(shared))


def small_rollout(action_dim: int = 9) -> Rollout:
    return random_rollout(rng, steps=3, envs=2, obs_dims={"state": 27}, action_dim=action_dim)


def test_a_rollout_the_learner_cannot_train_on_is_refused_on_reading():
    """A chunk with the wrong action size, other observation widths, or a NaN anywhere passes the size checks of
    its own fields; the learner's expectations catch it before it reaches a batch."""
    expected = {"obs_shapes": {"state": (27,)}, "action_dim": 9}
    assert read_rollout(roundtrip(rollout_msg(small_rollout())), **expected).actions.shape == (3, 2, 9)
    with pytest.raises(ValueError, match="action_dim is 4, expected 9"):
        read_rollout(roundtrip(rollout_msg(small_rollout(action_dim=4))), **expected)
    with pytest.raises(ValueError, match="observations"):
        read_rollout(roundtrip(rollout_msg(small_rollout())), obs_shapes={"embedding": (192,), "proprio": (18,)})
    for name in ("rewards", "values", "actions", "last_values"):
        poisoned = small_rollout()
        getattr(poisoned, name).flat[1] = np.nan
        with pytest.raises(ValueError, match=f"RolloutChunk {name}: 1 non-finite"):
            read_rollout(roundtrip(rollout_msg(poisoned)), **expected)
    poisoned = small_rollout()
    poisoned.obs["state"][0, 0, 0] = np.inf
    with pytest.raises(ValueError, match="RolloutChunk obs: 1 non-finite"):
        read_rollout(roundtrip(rollout_msg(poisoned)), **expected)


def test_step_messages_with_non_finite_values_or_other_sizes_are_refused():
    step = EnvStepArrays(
        sequence=3,
        reward=np.zeros(2, np.float32),
        done=np.zeros(2, bool),
        timeout=np.zeros(2, bool),
        success=np.zeros(2, bool),
        proprio=np.zeros((2, 18), np.float32),
        state=np.zeros((2, 0), np.float32),
        episode_return=np.zeros(2, np.float32),
        episode_length=np.zeros(2, np.uint32),
        episode_success=np.zeros(2, bool),
    )
    assert read_env_step(roundtrip(env_step_msg(step)), num_envs=2, proprio_dim=18).proprio.shape == (2, 18)
    with pytest.raises(ValueError, match="EnvStep proprio_dim is 18, expected 9"):
        read_env_step(roundtrip(env_step_msg(step)), proprio_dim=9)
    step.proprio[1, 3] = np.nan
    with pytest.raises(ValueError, match="EnvStep proprio: 1 non-finite"):
        read_env_step(roundtrip(env_step_msg(step)))
    step.proprio[1, 3] = 1e30  # finite, but a policy's layers overflow on it
    with pytest.raises(ValueError, match="EnvStep proprio: 1 non-finite or out-of-bounds"):
        read_env_step(roundtrip(env_step_msg(step)))
    images = image_batch_msg(0, np.zeros((2, 4, 4, 3), np.uint8))
    assert read_image_batch(roundtrip(images)).shape == (2, 4, 4, 3)
    for height, width in ((0, 4), (4, 0)):
        for image in images.images:
            image.height, image.width, image.step, image.data = height, width, width * 3, b""
        with pytest.raises(ValueError, match=f"image batch holds images of {height} x {width} pixels"):
            read_image_batch(roundtrip(images))
    images.images = []
    with pytest.raises(ValueError, match="holds no images"):
        read_image_batch(roundtrip(images))
    embeddings = np.ones((2, 8), np.float32)
    embeddings[0, 0] = np.inf
    with pytest.raises(ValueError, match="EmbeddingBatch data: 1 non-finite"):
        read_embedding_batch(roundtrip(embedding_batch_msg(0, embeddings, "default")))
    with pytest.raises(ValueError, match="EmbeddingBatch dim is 8, expected 192"):
        read_embedding_batch(roundtrip(embedding_batch_msg(0, np.ones((2, 8), np.float32), "default")), dim=192)
    with pytest.raises(ValueError, match="ActionBatch action_dim is 9, expected 23"):
        read_action_batch(roundtrip(action_batch_msg(0, 1, np.zeros((2, 9), np.float32))), action_dim=23)
