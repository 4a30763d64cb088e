"""numpy <-> sensor_msgs/Image for the 8-bit encodings precontrol uses: rgb8, bgr8, mono8.

Row padding (step > width * channels, as some cameras send) is handled on receive; sizes and encodings
that do not fit raise ValueError with the reason.
"""
import numpy as np
from sensor_msgs.msg import Image
from std_msgs.msg import Header

CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}


def numpy_to_image(pixels: np.ndarray, encoding: str = "rgb8", header: Header | None = None) -> Image:
    """(H, W, 3) uint8 for rgb8/bgr8 or (H, W) / (H, W, 1) uint8 for mono8 -> Image with step = W * channels."""
    if encoding not in CHANNELS:
        raise ValueError(f"unsupported encoding {encoding!r}; supported: {sorted(CHANNELS)}")
    if pixels.dtype != np.uint8:
        raise ValueError(f"image pixels must be uint8, got {pixels.dtype}")
    channels = CHANNELS[encoding]
    if channels == 1 and pixels.ndim == 3 and pixels.shape[2] == 1:
        pixels = pixels[:, :, 0]
    expected_ndim = 2 if channels == 1 else 3
    if pixels.ndim != expected_ndim or (channels == 3 and pixels.shape[2] != 3):
        raise ValueError(f"{encoding} needs shape {'(H, W)' if channels == 1 else '(H, W, 3)'}, "
                         f"got {pixels.shape}")
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width = pixels.shape[0], pixels.shape[1]
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = msg.width * channels
    msg.data = np.ascontiguousarray(pixels).tobytes()
    return msg


def image_to_numpy(msg: Image) -> np.ndarray:
    """Image -> read-only view (H, W, 3) for rgb8/bgr8 or (H, W) for mono8, channels as the message stores them."""
    if msg.encoding not in CHANNELS:
        raise ValueError(f"unsupported encoding {msg.encoding!r}; supported: {sorted(CHANNELS)}")
    channels = CHANNELS[msg.encoding]
    row_bytes = msg.width * channels
    if msg.step < row_bytes:
        raise ValueError(f"image step {msg.step} is shorter than a row of {msg.width} {msg.encoding} pixels")
    if len(msg.data) != msg.step * msg.height:
        raise ValueError(f"image data has {len(msg.data)} bytes, expected step {msg.step} x height {msg.height}")
    rows = np.frombuffer(msg.data, dtype=np.uint8).reshape(msg.height, msg.step)[:, :row_bytes]
    return rows.reshape(msg.height, msg.width, channels) if channels == 3 else rows


def image_to_rgb(msg: Image) -> np.ndarray:
    """Image -> (H, W, 3) uint8 in RGB order, whatever its supported encoding (mono8 is repeated)."""
    pixels = image_to_numpy(msg)
    if msg.encoding == "bgr8":
        return pixels[:, :, ::-1]
    if msg.encoding == "mono8":
        return np.repeat(pixels[:, :, None], 3, axis=2)
    return pixels
