"""Frozen visual encoders for the policy: uint8 camera images in, embeddings (before the final norm) out: the CLS
token or the patch tokens' mean, as the ViT's configuration says (ViTConfig.pool).

load_encoder("default") is the MAE checkpoint shipped in learner/pretrained/; "random" is the same architecture
with a fixed-seed random init (MVP's control baseline); a path loads an MVP checkpoint (.pth, key 'model') or a
safetensors ViT state dict in the same timm layout.
"""
import json
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from learner.heap import retain_freed_memory
from learner.vit import VIT_CONFIGS, ViTConfig, VisionTransformer

DEFAULT_CONFIG = "vit_tiny_d6_patch8_64"
"""The CPU default (see learner/pretrained/encoder.json for the figures behind the choice)."""
PRETRAINED_DIR = Path(__file__).parent / "pretrained"
RANDOM_SEED = 0
"""Seed of the "random" encoder, so that every run's random baseline is the same network."""

RUNTIMES = ("torch", "torch-compile", "onnxruntime", "onnxruntime-int8")
INT8_TOLERANCE = 0.02
"""Largest median relative error of int8 embeddings against fp32 at which fastest_single_frame_encoder picks
the int8 runtime (on simulator frames int8 errs by 0.8%, at most 1.1%; bf16 by 0.5%)."""
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# Keys that MVP/MAE/timm checkpoints may carry besides the encoder: decoders and classification heads.
IGNORED_PREFIXES = ("decoder_", "mask_token", "head.", "fc_norm.")
# normalize(x / 255) = x * _PIXEL_SCALE + _PIXEL_SHIFT per channel, both (3, 1, 1) float32.
_PIXEL_SCALE = 1 / (255 * torch.tensor(IMAGENET_STD)[:, None, None])
_PIXEL_SHIFT = -torch.tensor(IMAGENET_MEAN)[:, None, None] / torch.tensor(IMAGENET_STD)[:, None, None]


def normalize(x: torch.Tensor) -> torch.Tensor:
    """x: (N, 3, H, W) float in [0, 1] -> ImageNet-normalised (N, 3, H, W)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device)[:, None, None]
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device)[:, None, None]
    return (x - mean) / std


def center_crop_resize(x: torch.Tensor, size: int) -> torch.Tensor:
    """x: (N, 3, H, W) float or uint8 -> (N, 3, size, size), same dtype: the centred square of side min(H, W),
    resized (antialiased bilinear; uint8 results are rounded to integers)."""
    h, w = x.shape[-2:]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    x = x[..., top : top + side, left : left + side]
    if side != size:
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x


def crop_resize_uint8(images: np.ndarray | torch.Tensor, size: int) -> torch.Tensor:
    """images: (N, H, W, 3) uint8 -> (N, 3, size, size) uint8 (a channels-last view when H = W = size), centre-
    cropped and resized."""
    images = torch.as_tensor(images)
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"expected images (N, H, W, 3) uint8, got {tuple(images.shape)} {images.dtype}")
    # Resized while still uint8: torch's integer kernel on the channels-last view is ~8x faster than the float
    # one for a 640x480 frame (0.2 against 1.7 ms here), and rounds only what any camera pipeline rounds.
    return center_crop_resize(images.permute(0, 3, 1, 2), size)


def preprocess(images: np.ndarray | torch.Tensor, size: int) -> torch.Tensor:
    """images: (N, H, W, 3) uint8 -> (N, 3, size, size) float32, centre-cropped, resized, ImageNet-normalised."""
    # normalize(x / 255) as one multiply-add straight from uint8: half the time of the three passes (3 against 7
    # ms for 16 frames of 224 px here), equal to within 5e-7.
    return torch.addcmul(_PIXEL_SHIFT, crop_resize_uint8(images, size), _PIXEL_SCALE)


def native_bf16(device: torch.device) -> bool:
    """Whether the hardware computes bf16 natively: AMX / AVX-512-bf16 CPUs, bf16 GPUs. Elsewhere torch emulates
    it: on an AVX2-only AMD EPYC here a bf16 matmul ran at 1.4 against fp32's 63 GFLOP/s."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return ((torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
            and torch.backends.cpu.get_cpu_capability().startswith("AVX512"))


class FrozenEncoder:
    """A ViT in eval mode with frozen weights; encode() runs it under inference_mode.

    precision: "auto" (bf16 where native, see native_bf16), "fp32" or "bf16".
    runtime: "torch", or "onnxruntime": the ViT as an ONNX graph of one frame, preprocessing inside
    (learner.onnx_vit, built in memory in a fraction of a second), run by ONNX Runtime on CPU in fp32,
    `threads` threads, one frame per run. That is 2-3x faster than torch for one image at a time (the policy
    node: per-op overheads dominate), and slower for batches, where torch's bf16 matmuls win.
    "onnxruntime-int8": the same with the blocks' weights quantised to int8 and activations quantised per call
    (ONNX Runtime's dynamic quantisation): a quarter of the weight bytes, about 2x fp32's speed for one frame
    here, and embeddings within about 1% of fp32's.
    "torch-compile": torch with the ViT compiled by inductor, weights frozen into the graph. For ViT-S/16@224
    batches that is 1.1-1.6x torch's speed here (attention is then most of what remains); for the CPU default
    it gains nothing. Batches are padded to a power of two (at most max_batch), and each such size compiles on
    its first call (or in warm_up), 10-20 s here: a runtime for long-running batch work, not for start-up.
    onnx_model: for the onnxruntime runtimes, `vit` already as onnx_vit_model's graph
    (fastest_single_frame_encoder makes one for both); None builds it here.
    """

    def __init__(self, vit: VisionTransformer, precision: str = "auto", device: str | torch.device | None = None,
                 max_batch: int = 64, runtime: str = "torch", threads: int = 1, onnx_model=None):
        if precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision must be 'auto', 'fp32' or 'bf16', got {precision!r}")
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
        self.device = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
        if self.device.type == "cpu":
            retain_freed_memory()  # each pass would fault its activations' pages in again: 1.3-1.7x slower here
        onnx = runtime.startswith("onnxruntime")
        if onnx and (self.device.type != "cpu" or precision == "bf16"):
            raise ValueError(f"runtime {runtime!r} runs on CPU from fp32 weights; got device {self.device}, "
                             f"precision {precision!r} (use runtime 'torch' for those)")
        native = native_bf16(self.device)
        self.dtype = torch.bfloat16 if (precision == "bf16" or precision == "auto" and native) and not onnx \
            else torch.float32
        if precision == "bf16" and not native:
            warnings.warn(f"precision 'bf16' on a {self.device.type} without native bf16: torch emulates it, about "
                          "40x slower than fp32 on an AVX2 CPU; precision 'auto' chooses fp32 here", stacklevel=2)
        # The final norm is kept in fp32 before any cast: the policy trains its own copy from it.
        self._final_norm = {k: v.detach().float().clone() for k, v in vit.norm.state_dict().items()}
        self.vit = vit.to(device=self.device, dtype=self.dtype).eval().requires_grad_(False)
        self.config: ViTConfig = vit.config
        self.max_batch = max_batch
        self.runtime = runtime
        self._session = None
        self._compiled = None
        if runtime == "torch-compile":
            # dynamic=False: one graph per padded batch size, each specialised to its shapes. Every encoder's
            # graphs count against the recompile limit of VisionTransformer.forward's one code object (8).
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
            self._compiled = torch.compile(self.vit, dynamic=False)
        if onnx:
            from learner.onnx_vit import onnx_session  # with onnx: loaded only for these runtimes

            model = onnx_model if onnx_model is not None else onnx_vit_model(self.vit)
            self._session = onnx_session(model, threads, int8=runtime == "onnxruntime-int8")

    @property
    def embed_dim(self) -> int:
        return self.config.embed_dim

    @property
    def image_size(self) -> int:
        return self.config.image_size

    def final_norm_state(self) -> dict[str, torch.Tensor]:
        """The final LayerNorm's {'weight': (D,), 'bias': (D,)} in fp32, for the policy's trainable copy."""
        return {k: v.clone() for k, v in self._final_norm.items()}

    def encode(self, images: np.ndarray | torch.Tensor) -> np.ndarray:
        """images: (N, H, W, 3) uint8 -> (N, D) float32 embeddings before the final norm."""
        with torch.inference_mode():
            if self._session is not None:  # a graph of one uint8 frame, channels last
                pixels = crop_resize_uint8(images, self.image_size).permute(0, 2, 3, 1).contiguous().numpy()
                out = [self._session.run(None, {"images": frame[None]})[0] for frame in pixels]
                return np.concatenate(out) if out else np.zeros((0, self.embed_dim), np.float32)
            x = preprocess(images, self.image_size)
            out = [self._forward(chunk.to(device=self.device, dtype=self.dtype)).float().cpu()
                   for chunk in x.split(self.max_batch)]
        return torch.cat(out).numpy() if out else np.zeros((0, self.embed_dim), np.float32)

    def warm_up(self) -> None:
        """Runs every batch size that needs a first-call set-up (torch-compile: each padded size up to max_batch),
        so that a node pays it before it serves."""
        sizes = sorted({self._padded_size(n) for n in range(1, self.max_batch + 1)})
        for n in sizes if self._compiled is not None else [1]:
            self.encode(np.zeros((n, self.image_size, self.image_size, 3), np.uint8))

    def _padded_size(self, n: int) -> int:
        """The batch size a compiled graph runs for n images: the next power of two, at most max_batch."""
        return min(1 << (n - 1).bit_length(), self.max_batch)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (n, 3, S, S) preprocessed, n <= max_batch -> (n, D)."""
        if self._compiled is None:
            return self.vit(x)
        from torch._inductor import config as inductor_config  # loaded by torch.compile, not by torch

        padded = self._padded_size(len(x))
        # Graphs compile lazily, on a batch size's first call; torch.compile(options=...) does not reach freezing.
        with inductor_config.patch(freezing=True):
            return self._compiled(F.pad(x, (0, 0, 0, 0, 0, 0, 0, padded - len(x))))[:len(x)]


def onnx_vit_model(vit: VisionTransformer):
    """vit (fp32, CPU) as the ONNX graph of the onnxruntime runtimes: one uint8 frame in, this module's
    preprocessing inside (learner.onnx_vit.export_onnx)."""
    from learner.onnx_vit import export_onnx  # onnx takes a second to import: only these runtimes need it

    return export_onnx(vit, IMAGENET_MEAN, IMAGENET_STD)


def fastest_single_frame_encoder(make_vit: Callable[[], VisionTransformer], precision: str = "auto",
                                 device: str | torch.device | None = None, threads: int = 1,
                                 trials: int = 30) -> tuple[FrozenEncoder, dict[str, float]]:
    """The fastest runtime for one frame at a time, by measurement here: torch (at `precision`) and, on CPU,
    onnxruntime in fp32 and in int8 (this one only while its embeddings stay within INT8_TOLERANCE of fp32's),
    each built from a fresh make_vit() (the two onnxruntime ones from one export). -> (that encoder,
    {runtime: median ms per frame}).
    On this project's 2-core machine onnxruntime-int8 wins for the CPU default and torch's bf16 for ViT-S/16@224."""
    candidates = [FrozenEncoder(make_vit(), precision, device, runtime="torch")]
    if candidates[0].device.type == "cpu":
        try:
            model = onnx_vit_model(make_vit().eval())
        except Exception as error:  # a ViT the graph builder does not cover: torch it is
            warnings.warn(f"no onnxruntime encoder ({type(error).__name__}: {str(error)[:300]})", stacklevel=2)
            model = None
        for runtime in ("onnxruntime", "onnxruntime-int8") if model is not None else ():
            try:
                candidates.append(FrozenEncoder(make_vit(), "fp32", "cpu", runtime=runtime, threads=threads,
                                                onnx_model=model))
            except Exception as error:  # an op the quantiser does not know: the others remain
                warnings.warn(f"no {runtime} encoder ({type(error).__name__}: {str(error)[:300]})", stacklevel=2)
    size = candidates[0].image_size
    int8 = next((c for c in candidates if c.runtime == "onnxruntime-int8"), None)
    if int8 is not None:
        # Smooth shapes and noise, as camera frames have both: quantisation error grows with odd activations.
        ramp = np.linspace(0, 255, size, dtype=np.float32)
        checks = np.stack([np.broadcast_to(ramp[:, None, None], (size, size, 3)),
                           *np.random.default_rng(0).uniform(0, 255, (3, size, size, 3))]).astype(np.uint8)
        reference = FrozenEncoder(make_vit(), "fp32", "cpu").encode(checks)
        error = float(np.median(np.linalg.norm(int8.encode(checks) - reference, axis=1)
                                / np.maximum(np.linalg.norm(reference, axis=1), 1e-12)))
        if error > INT8_TOLERANCE:
            warnings.warn(f"not using onnxruntime-int8: its embeddings differ from fp32 by {100 * error:.1f}% "
                          f"(more than {100 * INT8_TOLERANCE:.0f}%)", stacklevel=2)
            candidates.remove(int8)
    frame = np.zeros((1, size, size, 3), np.uint8)
    times: dict[str, list[float]] = {c.runtime: [] for c in candidates}
    for _ in range(trials):  # interleaved, so that a busy neighbour slows all alike
        for c in candidates:
            started = time.perf_counter()
            c.encode(frame)
            times[c.runtime].append(1e3 * (time.perf_counter() - started))
    medians = {runtime: float(np.median(t[trials // 3:])) for runtime, t in times.items()}  # after warm-up
    return min(candidates, key=lambda c: medians[c.runtime]), medians


def config_from_dict(d: dict) -> ViTConfig:
    known = ViTConfig.__dataclass_fields__
    unknown = set(d) - set(known)
    if unknown:
        raise ValueError(f"unknown ViT configuration fields {sorted(unknown)}; known: {sorted(known)}")
    return ViTConfig(**d)


def shapes_config(state: dict[str, torch.Tensor]) -> dict:
    """What a timm-layout state dict's shapes say about its architecture (everything but the head count)."""
    try:
        embed_dim = state["cls_token"].shape[-1]
        patch_size = state["patch_embed.proj.weight"].shape[-1]
        grid = int(round((state["pos_embed"].shape[1] - 1) ** 0.5))
        depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
        mlp_ratio = state["blocks.0.mlp.fc1.weight"].shape[0] / embed_dim
    except (KeyError, ValueError) as e:
        raise ValueError(f"not a timm-layout ViT state dict (missing {e}); keys start with {sorted(state)[:5]}") from e
    return dict(image_size=grid * patch_size, patch_size=patch_size, embed_dim=embed_dim, depth=depth, mlp_ratio=mlp_ratio)


def check_state_shapes(vit: VisionTransformer, state: dict[str, torch.Tensor], source: str) -> None:
    """Raise a ValueError listing every missing, unexpected or mis-shaped key, with both shapes."""
    expected = {k: tuple(v.shape) for k, v in vit.state_dict().items()}
    problems = [f"missing {k} {shape}" for k, shape in expected.items() if k not in state]
    problems += [f"unexpected {k} {tuple(v.shape)}" for k, v in state.items() if k not in expected]
    problems += [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {shape}"
        for k, shape in expected.items() if k in state and tuple(state[k].shape) != shape
    ]
    if problems:
        raise ValueError(
            f"{source} does not fit ViT {vit.config}: " + "; ".join(problems[:8])
            + (f"; ... {len(problems) - 8} more" if len(problems) > 8 else "")
            + f". The checkpoint's shapes say {shapes_config(state)}"
        )


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """A timm-layout encoder state dict from .safetensors or .pth/.pt (torch.load with weights_only=True)."""
    if not path.is_file():
        raise FileNotFoundError(f"no encoder checkpoint at {path}")
    if path.suffix == ".safetensors":
        state = load_file(str(path))
    elif path.suffix in (".pth", ".pt"):
        state = torch.load(path, map_location="cpu", weights_only=True)
        state = state.get("model", state)
    else:
        raise ValueError(f"{path}: expected a .safetensors, .pth or .pt checkpoint")
    for prefix in ("model.encoder.", "encoder."):  # a learner.pretrain checkpoint / MAE state: keep its encoder
        if any(k.startswith(prefix) for k in state):
            state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
            break
    return {k: v for k, v in state.items() if not k.startswith(IGNORED_PREFIXES)}


def sidecar_config(path: Path) -> ViTConfig | None:
    """The ViT configuration from a JSON beside the checkpoint (same stem, .json), if there is one."""
    sidecar = path.with_suffix(".json")
    if not sidecar.is_file():
        return None
    meta = json.loads(sidecar.read_text())
    if "vit_config" not in meta:
        raise ValueError(f"{sidecar} has no 'vit_config' entry")
    return config_from_dict(meta["vit_config"])


def resolve_config(state: dict[str, torch.Tensor], path: Path, config: str | ViTConfig | None) -> ViTConfig:
    """The checkpoint's architecture: side-car JSON, else the caller's config, else the named config whose shapes
    match. The head count cannot be read from shapes, so a disagreement between sources is refused, and a head
    count that differs from a named configuration with identical shapes is warned about."""
    given = VIT_CONFIGS[config] if isinstance(config, str) else config
    stated = sidecar_config(path)
    if stated is not None and given is not None and stated != given:
        raise ValueError(f"{path.with_suffix('.json')} says the checkpoint is {stated}, but {given} was asked for"
                         + (" (wrong head count: features would be silently wrong)" if stated.num_heads != given.num_heads else ""))
    shapes = shapes_config(state)
    same_shapes = {name: c for name, c in VIT_CONFIGS.items() if {k: getattr(c, k) for k in shapes} == shapes}
    if stated is not None or given is not None:
        chosen = stated or given
        for name, c in same_shapes.items():
            if c.num_heads != chosen.num_heads and stated is None:
                warnings.warn(f"{path}: its shapes match {name}, which has {c.num_heads} heads, but it is being loaded "
                              f"with {chosen.num_heads}; if it was trained with {c.num_heads} heads its features will be "
                              "wrong without any error (shapes do not reveal the head count)", stacklevel=3)
        return chosen
    if not same_shapes:
        raise ValueError(f"{path}: shapes {shapes} match no named configuration in {sorted(VIT_CONFIGS)}; pass "
                         "config=ViTConfig(...) with the head count it was trained with")
    name, chosen = next(iter(same_shapes.items()))
    warnings.warn(f"{path}: no side-car JSON; taking the head count from the named configuration {name} "
                  f"({chosen.num_heads} heads), since shapes do not reveal it", stacklevel=3)
    return chosen


def build_random(config: ViTConfig, seed: int = RANDOM_SEED) -> VisionTransformer:
    """A ViT with MAE's initialisation drawn from a fixed seed, without touching the global RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return VisionTransformer(config)


def load_vit(source: str | Path = "default", config: str | ViTConfig | None = None) -> VisionTransformer:
    """The fp32 ViT behind load_encoder (see there)."""
    if source == "random":
        return build_random(VIT_CONFIGS[DEFAULT_CONFIG] if config is None else
                            (VIT_CONFIGS[config] if isinstance(config, str) else config))
    path = PRETRAINED_DIR / "encoder.safetensors" if source == "default" else Path(source)
    state = read_state_dict(path)
    vit = VisionTransformer(resolve_config(state, path, config))
    check_state_shapes(vit, state, str(path))
    vit.load_state_dict({k: v.float() for k, v in state.items()})
    return vit


def load_encoder(source: str | Path = "default", config: str | ViTConfig | None = None, precision: str = "auto",
                 device: str | torch.device | None = None, runtime: str = "torch") -> FrozenEncoder:
    """"default" (the shipped MAE encoder), "random" (fixed-seed init of config, default DEFAULT_CONFIG) or a
    checkpoint path. config: a name in VIT_CONFIGS or a ViTConfig, for checkpoints without a side-car JSON.
    precision, device, runtime: as FrozenEncoder."""
    return FrozenEncoder(load_vit(source, config), precision=precision, device=device, runtime=runtime)
