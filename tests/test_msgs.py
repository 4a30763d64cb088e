"""Interface package and conversions: round trips, clear errors, speed sanity, signed weights."""
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from msgs_py.image import image_from_cdr, image_to_numpy, image_to_rgb, numpy_to_image
from msgs_py.joints import joint_arrays, joint_state_msg
from msgs_py.metrics import metrics_msg, read_metrics
from msgs_py.rollout import Rollout, read_rollout, rollout_msg
from msgs_py.steps import (EnvStepArrays, action_batch_msg, embedding_batch_msg, embedding_msg, env_step_msg,
                           image_batch_msg, read_action_batch, read_embedding, read_embedding_batch,
                           read_env_step, read_image_batch)
from msgs_py.weights import WeightsRejected, pack_weights, verify_weights
from msgs_py.weights_key import KEY_ENV, KEY_FILE_ENV, load_weights_key, new_weights_key, write_key_file

rng = np.random.default_rng(0)


def test_interfaces_import_without_sourcing():
    env = {"PATH": "/usr/bin:/bin", "HOME": os.environ.get("HOME", "/tmp")}
    code = ("import precontrol_interfaces.msg as m; "
            "print(sorted(n for n in dir(m) if n[0].isupper()))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(sorted(["ActionBatch", "Embedding", "EmbeddingBatch", "EnvStep", "ImageBatch",
                                             "PolicyWeights", "RolloutChunk", "TrainingMetrics"]))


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
    return EnvStepArrays(sequence=17, reward=rng.standard_normal(n).astype(np.float32),
                         done=rng.random(n) < 0.5, timeout=rng.random(n) < 0.5, success=rng.random(n) < 0.5,
                         proprio=rng.standard_normal((n, p)).astype(np.float32),
                         state=rng.standard_normal((n, s)).astype(np.float32),
                         episode_return=rng.standard_normal(n).astype(np.float32),
                         episode_length=rng.integers(0, 500, n).astype(np.uint32),
                         episode_success=rng.random(n) < 0.5)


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
    t, n, a, e = 6, 4, 7, 3
    f32 = lambda *shape: rng.standard_normal(shape).astype(np.float32)  # noqa: E731
    rollout = Rollout(actor_id="actor0", policy_version=12, first_sequence=100,
                      obs={"embedding": f32(t, n, 32), "proprio": f32(t, n, 9)}, actions=f32(t, n, a),
                      log_probs=f32(t, n), values=f32(t, n), rewards=f32(t, n),
                      dones=(rng.random((t, n)) < 0.2).astype(np.float32),
                      timeouts=np.zeros((t, n), np.float32),
                      last_obs={"embedding": f32(n, 32), "proprio": f32(n, 9)}, last_values=f32(n),
                      episode_returns=f32(e), episode_lengths=f32(e), episode_successes=np.ones(e, np.float32))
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
