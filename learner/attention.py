"""Multi-head self-attention from a fused qkv projection, with an AMX kernel for bf16 inference on CPU.

`qkv_attention` is what the ViT calls. For bf16 CPU tensors without autograd, on a CPU with AMX, and head dims of
32 or 64, it runs learner/kernels/amx_attention.cpp (2.1-3.1x torch's CPU flash attention for ViT-S/16@224 here:
bench/attention_speed.py); everything else (fp32, training, GPUs, other CPUs) goes to torch's
scaled_dot_product_attention. The kernel is compiled with g++ on first use into the cache directory
(PRECONTROL_CACHE, default ~/.cache/precontrol), keyed by its source's hash. Without AMX the torch path serves;
without a compiler too, after one warning. PRECONTROL_AMX_ATTENTION=0 turns the kernel off.
"""
import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import torch
import torch.nn.functional as F

KERNEL_SOURCE = Path(__file__).parent / "kernels" / "amx_attention.cpp"
COMPILE_FLAGS = ["-O3", "-shared", "-fPIC", "-fopenmp", "-mavx512f", "-mavx512bw", "-mavx512bf16", "-mamx-tile", "-mamx-bf16"]
KERNEL_HEAD_DIMS = (32, 64)
MIN_WORK_PER_THREAD = 1 << 16
"""Score entries (tokens^2 x heads x images) a thread must have before another one joins: waking a thread costs
microseconds, more than the CPU default's whole attention at batch 1."""

_lock = threading.Lock()
_kernel = None
_kernel_failed = False


def cache_dir() -> Path:
    return Path(os.environ.get("PRECONTROL_CACHE") or Path.home() / ".cache" / "precontrol")


def build_kernel(out_dir: Path | None = None) -> Path:
    """Compiles the kernel (if its hash is not built yet) -> the shared library's path. Raises on failure."""
    source = KERNEL_SOURCE.read_bytes()
    key = hashlib.sha256(source + " ".join(COMPILE_FLAGS).encode()).hexdigest()[:16]
    library = (out_dir or cache_dir() / "kernels") / f"amx_attention-{key}.so"
    if library.exists():
        return library
    compiler = shutil.which(os.environ.get("CXX", "g++"))
    if compiler is None:
        raise RuntimeError("no C++ compiler (g++, or $CXX) on PATH")
    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=library.parent) as tmp:  # renamed into place: no half-written library
        built = Path(tmp) / library.name
        result = subprocess.run([compiler, *COMPILE_FLAGS, str(KERNEL_SOURCE), "-o", str(built)],
                                capture_output=True, text=True)
        if result.returncode:
            raise RuntimeError(f"{compiler} failed on {KERNEL_SOURCE.name}:\n{result.stderr[-2000:]}")
        built.replace(library)
    return library


def amx_kernel():
    """The loaded kernel library, or None where it cannot run here (no AMX, no compiler: warned once)."""
    global _kernel, _kernel_failed
    if _kernel is not None or _kernel_failed or os.environ.get("PRECONTROL_AMX_ATTENTION") == "0":
        return _kernel
    with _lock:
        if _kernel is None and not _kernel_failed:
            if not torch.cpu._is_amx_tile_supported():  # nothing to warn about: the kernel is not for this CPU
                _kernel_failed = True
                return None
            try:
                lib = ctypes.CDLL(str(build_kernel()))
                if lib.amx_attention_init() != 0:
                    raise RuntimeError("Linux refused the AMX tile state (arch_prctl ARCH_REQ_XCOMP_PERM)")
                lib.amx_attention_bf16.argtypes = [ctypes.c_void_p, ctypes.c_void_p] + [ctypes.c_int64] * 4 + [
                    ctypes.c_float, ctypes.c_int]
                _kernel = lib
            except Exception as error:  # the torch path serves instead
                _kernel_failed = True
                warnings.warn(f"AMX attention kernel unavailable, using torch's: {error}", stacklevel=2)
    return _kernel


@torch.library.custom_op("precontrol::amx_attention", mutates_args=())
def amx_attention(qkv: torch.Tensor, num_heads: int) -> torch.Tensor:
    """qkv: (N, T, 3 * D) bf16 contiguous on CPU -> (N, T, D), by the AMX kernel (amx_kernel() must be loaded)."""
    n, t, three_d = qkv.shape
    d = three_d // 3
    out = torch.empty(n, t, d, dtype=qkv.dtype)
    jobs = n * num_heads
    threads = max(1, min(torch.get_num_threads(), jobs, t * t * jobs // MIN_WORK_PER_THREAD))
    rc = _kernel.amx_attention_bf16(qkv.data_ptr(), out.data_ptr(), n, t, num_heads, d // num_heads,
                                    (d // num_heads) ** -0.5, threads)
    if rc:
        raise RuntimeError(f"amx_attention_bf16 returned {rc} (-1: out of memory)")
    return out


@amx_attention.register_fake
def _(qkv: torch.Tensor, num_heads: int) -> torch.Tensor:
    n, t, three_d = qkv.shape
    return qkv.new_empty(n, t, three_d // 3)


@torch.compiler.assume_constant_result
def kernel_available() -> bool:
    """Whether the AMX kernel runs here (a constant to torch.compile, which need not trace its loading)."""
    return amx_kernel() is not None


def bf16_cpu_inference(x: torch.Tensor) -> bool:
    """Whether x is a bf16 CPU tensor that no gradient will flow through: what the ViT's fast paths (this kernel,
    learner.vit's fused GELU) take; training and everything else keep torch's ops and their autograd."""
    return (x.dtype == torch.bfloat16 and x.device.type == "cpu"
            and not (torch.is_grad_enabled() and x.requires_grad))


def uses_kernel(qkv: torch.Tensor, num_heads: int) -> bool:
    """Whether qkv_attention runs the AMX kernel for this input."""
    return (bf16_cpu_inference(qkv) and qkv.dim() == 3 and qkv.shape[-1] // 3 // num_heads in KERNEL_HEAD_DIMS
            and kernel_available())


def sdpa_attention(qkv: torch.Tensor, num_heads: int) -> torch.Tensor:
    """qkv_attention by torch's scaled_dot_product_attention, at qkv's dtype: (N, T, 3 * D) -> (N, T, D)."""
    n, t, three_d = qkv.shape
    d = three_d // 3  # explicit, not -1: an empty batch must reshape too
    q, k, v = qkv.reshape(n, t, 3, num_heads, d // num_heads).permute(2, 0, 3, 1, 4)
    return F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(n, t, d)


def qkv_attention(qkv: torch.Tensor, num_heads: int) -> torch.Tensor:
    """qkv: (N, T, 3 * D), the fused projection's output ([q | k | v], each D = num_heads x head_dim)
    -> (N, T, D), softmax(q k^T / sqrt(head_dim)) v per head, heads concatenated."""
    if uses_kernel(qkv, num_heads):
        return amx_attention(qkv.contiguous(), num_heads)
    return sdpa_attention(qkv, num_heads)
