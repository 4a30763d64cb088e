"""Reading encoder checkpoints: the shipped default, fixed-seed random init, ViT state dicts in the timm
layout (MVP's .pth, key 'model'; safetensors; learner.vision.pretrain's checkpoints), with the architecture
resolved from a side-car JSON, the caller's config or the shapes, and the named external encoders
(learner.vision.dinov2's "dinov2-vits14")."""

import json
import warnings
from pathlib import Path

import torch
from safetensors.torch import load_file

from learner.vision import dinov2
from learner.vision.vit import VIT_CONFIGS, VisionTransformer, ViTConfig

DEFAULT_CONFIG = "vit_tiny_d6_patch8_64"
"""The CPU default (see learner/vision/pretrained/encoder.json for the figures behind the choice)."""


PRETRAINED_DIR = Path(__file__).parent / "pretrained"

SHIPPED = {"default": "encoder.safetensors", "slotmim": "slotmim.safetensors"}
"""The encoders shipped in PRETRAINED_DIR, by name: "default" is the MAE (encoder.json), "slotmim" the SlotMIM
(slotmim.json); each manifest beside its weights holds the architecture, data, command and figures."""


def checkpoint_file(source: str | Path) -> Path:
    """A shipped encoder's weights file by its name (SHIPPED), else the source as a path."""
    return PRETRAINED_DIR / SHIPPED[source] if isinstance(source, str) and source in SHIPPED else Path(source)


RANDOM_SEED = 0
"""Seed of the "random" encoder, so that every run's random baseline is the same network."""


# Keys that MVP/MAE/timm checkpoints may carry besides the encoder: decoders and classification heads.
IGNORED_PREFIXES = ("decoder_", "mask_token", "head.", "fc_norm.")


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
    return dict(
        image_size=grid * patch_size, patch_size=patch_size, embed_dim=embed_dim, depth=depth, mlp_ratio=mlp_ratio
    )


def check_state_shapes(vit: VisionTransformer, state: dict[str, torch.Tensor], source: str) -> None:
    """Raise a ValueError listing every missing, unexpected or mis-shaped key, with both shapes."""
    expected = {k: tuple(v.shape) for k, v in vit.state_dict().items()}
    problems = [f"missing {k} {shape}" for k, shape in expected.items() if k not in state]
    problems += [f"unexpected {k} {tuple(v.shape)}" for k, v in state.items() if k not in expected]
    problems += [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {shape}"
        for k, shape in expected.items()
        if k in state and tuple(state[k].shape) != shape
    ]
    if problems:
        raise ValueError(
            f"{source} does not fit ViT {vit.config}: "
            + "; ".join(problems[:8])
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
    for prefix in ("model.encoder.", "encoder."):  # a learner.vision.pretrain checkpoint / MAE state: keep its encoder
        if any(k.startswith(prefix) for k in state):
            state = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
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
        raise ValueError(
            f"{path.with_suffix('.json')} says the checkpoint is {stated}, but {given} was asked for"
            + (" (wrong head count: features would be silently wrong)" if stated.num_heads != given.num_heads else "")
        )
    shapes = shapes_config(state)
    same_shapes = {name: c for name, c in VIT_CONFIGS.items() if {k: getattr(c, k) for k in shapes} == shapes}
    chosen = stated if stated is not None else given
    if chosen is not None:
        for name, c in same_shapes.items():
            if c.num_heads != chosen.num_heads and stated is None:
                warnings.warn(
                    f"{path}: its shapes match {name}, which has {c.num_heads} heads, but it is being loaded "
                    f"with {chosen.num_heads}; if it was trained with {c.num_heads} heads its features will be "
                    "wrong without any error (shapes do not reveal the head count)",
                    stacklevel=3,
                )
        return chosen
    if not same_shapes:
        raise ValueError(
            f"{path}: shapes {shapes} match no named configuration in {sorted(VIT_CONFIGS)}; pass "
            "config=ViTConfig(...) with the head count it was trained with"
        )
    name, chosen = next(iter(same_shapes.items()))
    warnings.warn(
        f"{path}: no side-car JSON; taking the head count from the named configuration {name} "
        f"({chosen.num_heads} heads), since shapes do not reveal it",
        stacklevel=3,
    )
    return chosen


def build_random(config: ViTConfig, seed: int = RANDOM_SEED) -> VisionTransformer:
    """A ViT with MAE's initialisation drawn from a fixed seed, without touching the global RNG."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return VisionTransformer(config)


def load_vit(source: str | Path = "default", config: str | ViTConfig | None = None) -> VisionTransformer:
    """The fp32 ViT behind load_encoder (see there); also "dinov2-vits14" (DINOv2 ViT-S/14 at the image size its
    manifest chooses) or "dinov2-vits14@SIZE" (at SIZE px, a multiple of 14), whose architecture is fixed."""
    if dinov2.is_dinov2(source):
        if config is not None:
            raise ValueError(
                f"{source!r} has a fixed architecture; got config {config!r} (choose the image size as "
                f"'{dinov2.NAME}@SIZE')"
            )
        return dinov2.load_dinov2(str(source))
    if source == "random":
        return build_random(
            VIT_CONFIGS[DEFAULT_CONFIG]
            if config is None
            else (VIT_CONFIGS[config] if isinstance(config, str) else config)
        )
    path = checkpoint_file(source)
    state = read_state_dict(path)
    vit = VisionTransformer(resolve_config(state, path, config))
    check_state_shapes(vit, state, str(path))
    vit.load_state_dict({k: v.float() for k, v in state.items()})
    return vit
