"""numpy <-> the per-step messages between sim, encoder and actor: EnvStep, ImageBatch, EmbeddingBatch,
Embedding, TokenBatch, ActionBatch. Senders build messages from batched arrays (N = envs of one sim node); receivers
get read-only views shaped back, or a ValueError saying which field does not fit.
"""

from dataclasses import dataclass

import numpy as np
from precontrol_interfaces.msg import ActionBatch, Embedding, EmbeddingBatch, EnvStep, ImageBatch, TokenBatch
from std_msgs.msg import Header

from msgs_py.fields import (
    bool_field,
    check_bounded,
    check_dim,
    float16_field,
    float32_field,
    read_array,
    read_bools,
    uint32_field,
)
from msgs_py.image import numpy_to_image
from msgs_py.image_codec import image_to_rgb


@dataclass
class EnvStepArrays:
    """One EnvStep as arrays; N envs."""

    sequence: int
    reward: np.ndarray
    """(N,) float32"""
    done: np.ndarray
    """(N,) bool"""
    timeout: np.ndarray
    """(N,) bool"""
    success: np.ndarray
    """(N,) bool"""
    proprio: np.ndarray
    """(N, P) float32"""
    state: np.ndarray
    """(N, S) float32; S = 0 when the sim sends no oracle state"""
    episode_return: np.ndarray
    """(N,) float32, valid where done"""
    episode_length: np.ndarray
    """(N,) uint32, valid where done"""
    episode_success: np.ndarray
    """(N,) bool, valid where done"""

    @property
    def num_envs(self) -> int:
        return self.reward.shape[0]


def env_step_msg(step: EnvStepArrays, header: Header | None = None) -> EnvStep:
    n = step.num_envs
    for name in ("done", "timeout", "success", "episode_return", "episode_length", "episode_success"):
        if np.shape(getattr(step, name)) != (n,):
            raise ValueError(f"EnvStep {name} has shape {np.shape(getattr(step, name))}, expected ({n},)")
    for name in ("proprio", "state"):
        if np.ndim(getattr(step, name)) != 2 or np.shape(getattr(step, name))[0] != n:
            raise ValueError(f"EnvStep {name} has shape {np.shape(getattr(step, name))}, expected ({n}, dim)")
    msg = EnvStep(sequence=step.sequence, num_envs=n, proprio_dim=step.proprio.shape[1], state_dim=step.state.shape[1])
    if header is not None:
        msg.header = header
    msg.reward = float32_field(step.reward)
    msg.done = bool_field(step.done)
    msg.timeout = bool_field(step.timeout)
    msg.success = bool_field(step.success)
    msg.proprio = float32_field(step.proprio)
    msg.state = float32_field(step.state)
    msg.episode_return = float32_field(step.episode_return)
    msg.episode_length = uint32_field(step.episode_length)
    msg.episode_success = bool_field(step.episode_success)
    return msg


def read_env_step(
    msg: EnvStep, num_envs: int | None = None, proprio_dim: int | None = None, state_dim: int | None = None
) -> EnvStepArrays:
    """EnvStep -> arrays (read-only views); ValueError naming the field when a size does not fit, a float is
    not finite or out of bounds (fields.MAX_MAGNITUDE), or a dimension differs from the one given (None: any)."""
    n = msg.num_envs
    check_dim("EnvStep num_envs", n, num_envs)
    check_dim("EnvStep proprio_dim", msg.proprio_dim, proprio_dim)
    check_dim("EnvStep state_dim", msg.state_dim, state_dim)
    return EnvStepArrays(
        sequence=msg.sequence,
        reward=read_array(msg.reward, np.float32, (n,), "EnvStep reward", bounded=True),
        done=read_bools(msg.done, n, "EnvStep done"),
        timeout=read_bools(msg.timeout, n, "EnvStep timeout"),
        success=read_bools(msg.success, n, "EnvStep success"),
        proprio=read_array(msg.proprio, np.float32, (n, msg.proprio_dim), "EnvStep proprio", bounded=True),
        state=read_array(msg.state, np.float32, (n, msg.state_dim), "EnvStep state", bounded=True),
        episode_return=read_array(msg.episode_return, np.float32, (n,), "EnvStep episode_return", bounded=True),
        episode_length=read_array(msg.episode_length, np.uint32, (n,), "EnvStep episode_length"),
        episode_success=read_bools(msg.episode_success, n, "EnvStep episode_success"),
    )


def image_batch_msg(sequence: int, images: np.ndarray, header: Header | None = None) -> ImageBatch:
    """images (N, H, W, 3) uint8 RGB -> ImageBatch of N rgb8 Images sharing the batch's header."""
    if images.ndim != 4 or images.shape[3] != 3:
        raise ValueError(f"image batch needs shape (N, H, W, 3), got {images.shape}")
    msg = ImageBatch(sequence=sequence)
    if header is not None:
        msg.header = header
    msg.images = [numpy_to_image(image, "rgb8", msg.header) for image in images]
    return msg


def read_image_batch(msg: ImageBatch) -> np.ndarray:
    """ImageBatch -> (N, H, W, 3) uint8 RGB (a copy); the images must share one size, of at least one pixel."""
    if not msg.images:
        raise ValueError("image batch holds no images")
    sizes = {(image.height, image.width) for image in msg.images}
    if len(sizes) != 1:
        raise ValueError(f"image batch mixes image sizes {sorted(sizes)}")
    ((height, width),) = sizes
    if not height or not width:
        raise ValueError(f"image batch holds images of {height} x {width} pixels")
    return np.stack([image_to_rgb(image) for image in msg.images])


def embedding_batch_msg(
    sequence: int, embeddings: np.ndarray, encoder: str, header: Header | None = None
) -> EmbeddingBatch:
    """embeddings (N, D) -> EmbeddingBatch."""
    if embeddings.ndim != 2:
        raise ValueError(f"embedding batch needs shape (N, D), got {embeddings.shape}")
    msg = EmbeddingBatch(sequence=sequence, encoder=encoder, num_envs=embeddings.shape[0], dim=embeddings.shape[1])
    if header is not None:
        msg.header = header
    msg.data = float32_field(embeddings)
    return msg


def read_embedding_batch(msg: EmbeddingBatch, num_envs: int | None = None, dim: int | None = None) -> np.ndarray:
    """EmbeddingBatch -> (N, D) float32 view; ValueError when a size does not fit, a value is not finite or out of
    bounds (fields.MAX_MAGNITUDE), or N or D differs from the one given (None: any)."""
    check_dim("EmbeddingBatch num_envs", msg.num_envs, num_envs)
    check_dim("EmbeddingBatch dim", msg.dim, dim)
    return read_array(msg.data, np.float32, (msg.num_envs, msg.dim), "EmbeddingBatch data", bounded=True)


def embedding_msg(
    sequence: int, env_id: int, embedding: np.ndarray, encoder: str, header: Header | None = None
) -> Embedding:
    """embedding (D,) of one env's image -> Embedding."""
    if embedding.ndim != 1:
        raise ValueError(f"embedding needs shape (D,), got {embedding.shape}")
    msg = Embedding(sequence=sequence, env_id=env_id, encoder=encoder)
    if header is not None:
        msg.header = header
    msg.data = float32_field(embedding)
    return msg


def read_embedding(msg: Embedding) -> np.ndarray:
    """Embedding -> (D,) float32 view."""
    return np.frombuffer(msg.data, dtype=np.float32)


def token_batch_msg(sequence: int, tokens: np.ndarray, encoder: str, header: Header | None = None) -> TokenBatch:
    """patch tokens (N, L, D) -> TokenBatch in half precision; ValueError for another shape, or a token that half
    precision cannot hold (beyond +-65504: it would arrive as infinity)."""
    if tokens.ndim != 3:
        raise ValueError(f"token batch needs shape (N, L, D), got {tokens.shape}")
    n, length, dim = tokens.shape
    msg = TokenBatch(sequence=sequence, encoder=encoder, num_envs=n, num_tokens=length, dim=dim)
    if header is not None:
        msg.header = header
    msg.data = float16_field(tokens)
    return msg


def read_token_batch(
    msg: TokenBatch, num_envs: int | None = None, num_tokens: int | None = None, dim: int | None = None
) -> np.ndarray:
    """TokenBatch -> (N, L, D) float32 (a copy); ValueError when a size does not fit, a value is not finite or out
    of bounds, or N, L or D differs from the one given (None: any)."""
    check_dim("TokenBatch num_envs", msg.num_envs, num_envs)
    check_dim("TokenBatch num_tokens", msg.num_tokens, num_tokens)
    check_dim("TokenBatch dim", msg.dim, dim)
    shape = (msg.num_envs, msg.num_tokens, msg.dim)
    tokens = read_array(msg.data, np.float16, shape, "TokenBatch data").astype(np.float32)
    check_bounded(tokens, "TokenBatch data")
    return tokens


def action_batch_msg(
    sequence: int, policy_version: int, actions: np.ndarray, header: Header | None = None
) -> ActionBatch:
    """actions (N, A) in [-1, 1] -> ActionBatch answering the EnvStep `sequence`."""
    if actions.ndim != 2:
        raise ValueError(f"action batch needs shape (N, A), got {actions.shape}")
    msg = ActionBatch(
        sequence=sequence, policy_version=policy_version, num_envs=actions.shape[0], action_dim=actions.shape[1]
    )
    if header is not None:
        msg.header = header
    msg.actions = float32_field(actions)
    return msg


def read_action_batch(msg: ActionBatch, num_envs: int | None = None, action_dim: int | None = None) -> np.ndarray:
    """ActionBatch -> (N, A) float32 view; ValueError when a size does not fit, a value is not finite or out of
    bounds (it would reach the sim), or N or A differs from the one given (None: any)."""
    check_dim("ActionBatch num_envs", msg.num_envs, num_envs)
    check_dim("ActionBatch action_dim", msg.action_dim, action_dim)
    return read_array(msg.actions, np.float32, (msg.num_envs, msg.action_dim), "ActionBatch actions", bounded=True)
