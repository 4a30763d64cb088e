"""Frozen visual encoders for the policy: uint8 camera images in, embeddings (before the final norm) out: the CLS
token or the patch tokens' mean, as the ViT's configuration says (ViTConfig.pool).

load_encoder("default") is the MAE checkpoint shipped in learner/vision/pretrained/, load_encoder("slotmim") the
SlotMIM one beside it; "random" is the same architecture with a fixed-seed random init (MVP's control baseline); a
path loads an MVP checkpoint (.pth, key 'model') or a safetensors ViT state dict in the same timm layout.
"""

import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from learner.heap import retain_freed_memory
from learner.vision.cpu_fast_paths import native_bf16
from learner.vision.loading import load_vit
from learner.vision.preprocess import IMAGENET_MEAN, IMAGENET_STD, crop_resize_uint8, preprocess
from learner.vision.vit import VisionTransformer, ViTConfig

RUNTIMES = ("torch", "torch-compile", "onnxruntime", "onnxruntime-int8")


class FrozenEncoder:
    """A ViT in eval mode with frozen weights; encode() runs it under inference_mode.

    precision: "auto" (bf16 where native, see native_bf16), "fp32" or "bf16".
    runtime: "torch", or "onnxruntime": the ViT as an ONNX graph of one frame, preprocessing inside
    (learner.vision.onnx_vit, built in memory), run by ONNX Runtime on CPU in fp32, `threads` threads, one frame
    per run. It is for one image at a time (the policy node), where torch's per-op overheads dominate; for
    batches torch's bf16 matmuls win.
    "onnxruntime-int8": the same with the blocks' weights quantised to int8 and activations quantised per call
    (ONNX Runtime's dynamic quantisation): a quarter of the weight bytes, faster than fp32 for one frame, and
    embeddings close to fp32's.
    "torch-compile": torch with the ViT compiled by inductor, weights frozen into the graph: it pays off for
    ViT-S/16@224 batches (attention is then most of what remains), little or not at all for the CPU default.
    Batches are padded to a power of two (at most max_batch), and each such size compiles on its first call (or
    in warm_up), which takes seconds: a runtime for long-running batch work, not for start-up.
    How the runtimes compare, measured: docs/results/encoder-speed.md.
    onnx_model: for the onnxruntime runtimes, `vit` already as onnx_vit_model's graph
    (fastest_single_frame_encoder makes one for both); None builds it from `vit`.
    """

    def __init__(
        self,
        vit: VisionTransformer,
        precision: str = "auto",
        device: str | torch.device | None = None,
        max_batch: int = 64,
        runtime: str = "torch",
        threads: int = 1,
        onnx_model=None,
    ):
        if precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision must be 'auto', 'fp32' or 'bf16', got {precision!r}")
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime must be one of {RUNTIMES}, got {runtime!r}")
        self.device = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
        if self.device.type == "cpu":
            retain_freed_memory()  # else each pass faults its activations' pages in again (learner/heap.py)
        onnx = runtime.startswith("onnxruntime")
        if onnx and (self.device.type != "cpu" or precision == "bf16"):
            raise ValueError(
                f"runtime {runtime!r} runs on CPU from fp32 weights; got device {self.device}, "
                f"precision {precision!r} (use runtime 'torch' for those)"
            )
        native = native_bf16(self.device)
        self.dtype = (
            torch.bfloat16 if (precision == "bf16" or precision == "auto" and native) and not onnx else torch.float32
        )
        if precision == "bf16" and not native:
            warnings.warn(
                f"precision 'bf16' on a {self.device.type} without native bf16: torch emulates it, tens of "
                "times slower than fp32 on an AVX2-only CPU; precision 'auto' chooses fp32 on this device",
                stacklevel=2,
            )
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
            from learner.vision.onnx_vit import onnx_session  # with onnx: loaded only for these runtimes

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
            out = [
                self._forward(chunk.to(device=self.device, dtype=self.dtype)).float().cpu()
                for chunk in x.split(self.max_batch)
            ]
        return torch.cat(out).numpy() if out else np.zeros((0, self.embed_dim), np.float32)

    def encode_tokens(self, images: np.ndarray | torch.Tensor) -> np.ndarray:
        """images: (N, H, W, 3) uint8 -> every token (N, 1 + L, D) float32, CLS first, before the final norm.

        For heads that pool the tokens themselves (the benchmark's attentive pooling); always the torch
        runtime's eager ViT, since the other runtimes' graphs end at the pooled embedding."""
        with torch.inference_mode():
            x = preprocess(images, self.image_size)
            out = [
                self.vit.forward_features(chunk.to(device=self.device, dtype=self.dtype)).float().cpu()
                for chunk in x.split(self.max_batch)
            ]
        shape = (0, self.config.num_patches + 1, self.embed_dim)
        return torch.cat(out).numpy() if out else np.zeros(shape, np.float32)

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
            return self._compiled(F.pad(x, (0, 0, 0, 0, 0, 0, 0, padded - len(x))))[: len(x)]


def onnx_vit_model(vit: VisionTransformer):
    """vit (fp32, CPU) as the ONNX graph of the onnxruntime runtimes: one uint8 frame in, this module's
    preprocessing inside (learner.vision.onnx_vit.export_onnx)."""
    from learner.vision.onnx_vit import export_onnx  # onnx takes a second to import: only these runtimes need it

    return export_onnx(vit, IMAGENET_MEAN, IMAGENET_STD)


def load_encoder(
    source: str | Path = "default",
    config: str | ViTConfig | None = None,
    precision: str = "auto",
    device: str | torch.device | None = None,
    runtime: str = "torch",
) -> FrozenEncoder:
    """ "default" (the shipped MAE encoder), "slotmim" (the shipped SlotMIM encoder; loading.SHIPPED), "random"
    (fixed-seed init of config, default DEFAULT_CONFIG) or a checkpoint path. config: a name in VIT_CONFIGS or a
    ViTConfig, for checkpoints without a side-car JSON.
    precision, device, runtime: as FrozenEncoder."""
    return FrozenEncoder(load_vit(source, config), precision=precision, device=device, runtime=runtime)
