"""Pre-training command: python -m learner.vision.pretrain --data data/images --out runs/mae [--epochs N ...]
[--method mae | slotmim].

As the MAE paper: AdamW (0.9, 0.95), weight decay 0.05 (not on biases and norms), lr = base_lr x batch / 256 with
linear warmup then half-cycle cosine, random resized crop (scale 0.2-1) + horizontal flip, 75% per-sample masking,
MSE on masked patches of per-patch-normalised pixels. `--method slotmim` trains learner.vision.slotmim instead
(its two views, block masks and schedules: see that module), sharing the data, schedule clock, checkpoints,
progress and figures; its held-out figure is the teacher's prototype assignments (assign_latest.png: image | map).

The run directory gets: progress (tqdm bar with img/s and ETA), metrics.jsonl, loss_curve.png, reconstructions of
held-out images (recon_latest.png: original | masked | reconstruction), a resumable checkpoint
(checkpoint.safetensors + checkpoint.json, replaced atomically every checkpoint_every steps) and the encoder
export (encoder.safetensors + encoder.json, the manifest that learner.vision.encoder.load_encoder reads).
"""

import argparse
import dataclasses
import json
import math
import os
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from PIL import Image  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402
from tqdm import tqdm  # noqa: E402

from learner.metrics import save_figure  # noqa: E402
from learner.vision.image_data import ImageFolder, build_image_bank  # noqa: E402
from learner.vision.mae import MAEConfig, MaskedAutoencoderViT  # noqa: E402
from learner.vision.preprocess import IMAGENET_MEAN, IMAGENET_STD, center_crop_resize, normalize  # noqa: E402
from learner.vision.slotmim import (  # noqa: E402
    SlotMIM,
    SlotMIMConfig,
    make_batch,
    teacher_momentum_at,
    teacher_temp_at,
    weight_decay_at,
)

METHODS = {"mae": "masked autoencoder (learner.vision.mae)", "slotmim": "SlotMIM (learner.vision.slotmim)"}
"""The pre-training methods, by the name --method takes."""


@dataclass(frozen=True)
class PretrainConfig:
    """One pre-training run (MAE or SlotMIM)."""

    data: str = "data/images"
    """Image folder whose immediate subfolders are the sources (deploy/gather_images.sh fills it)."""
    out: str = "runs/mae"
    """Run directory: checkpoints, metrics, figures, the encoder export."""
    bank_size: int = 96
    """Images are kept in memory as squares of this side; random crops are taken from them."""
    epochs: float = 20.0
    """Passes over the training images; fixes the length of the lr schedule. A fraction is allowed, so that runs
    on data sets of different sizes can be given one step budget (steps = images // batch_size * epochs)."""
    batch_size: int = 128
    """Images per optimiser step."""
    base_lr: float = 1.5e-4
    """MAE's base learning rate; the lr is base_lr x batch_size / 256."""
    min_lr: float = 0.0
    """Floor of the cosine schedule."""
    warmup_epochs: float = 1.0
    """Linear warmup length, in epochs (fractions allowed)."""
    weight_decay: float = 0.05
    """AdamW weight decay (not applied to biases and norm weights)."""
    crop_scale_min: float = 0.2
    """Smallest area fraction of a random resized crop."""
    holdout: int = 16
    """Images kept out of training for the reconstruction figure and held-out loss."""
    checkpoint_every: int = 200
    """Steps between checkpoints, figures and the encoder export."""
    time_budget_minutes: float = 0.0
    """If > 0, the lr schedule runs on training time: warmup and cosine follow the larger of the fractions of
    steps and of this budget spent, and training ends when either is spent (a shared CPU's speed varies by
    several times; this keeps the schedule complete). 0 = schedule by steps only."""
    max_minutes: float = 0.0
    """Stop (with a checkpoint) after this much training time in this invocation; 0 = no limit."""
    max_steps: int = 0
    """Stop (with a checkpoint) once this many steps are done in all; 0 = no limit (the schedule still spans the
    whole run, so a resume continues it exactly)."""
    threads: int = 0
    """torch intra-op threads; 0 = torch's default."""
    seed: int = 0
    """Seeds the model init, the hold-out split, the data order, the crops and the masks."""
    export_dtype: str = "fp16"
    """Precision of the exported encoder weights: fp16 or fp32."""
    method: str = "mae"
    """Pre-training method: a key of METHODS."""
    mae: MAEConfig = MAEConfig()
    """The MAE model (method "mae")."""
    slotmim: SlotMIMConfig = SlotMIMConfig()
    """The SlotMIM model and its schedules (method "slotmim"; its weight decay replaces weight_decay)."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {sorted(METHODS)}, got {self.method!r}")


RUNTIME_FIELDS = ("max_minutes", "max_steps", "threads")
"""Fields that may change when a run is resumed; the rest is fixed by the checkpoint."""


def lr_at(cfg: PretrainConfig, epoch: float) -> float:
    """MAE's schedule at a fractional epoch: linear warmup, then half-cycle cosine to min_lr."""
    lr = cfg.base_lr * cfg.batch_size / 256
    if epoch < cfg.warmup_epochs:
        return lr * epoch / cfg.warmup_epochs
    progress = (epoch - cfg.warmup_epochs) / max(cfg.epochs - cfg.warmup_epochs, 1e-8)
    return cfg.min_lr + (lr - cfg.min_lr) * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def random_resized_crop(x: torch.Tensor, size: int, scale_min: float, generator: torch.Generator) -> torch.Tensor:
    """x: (N, 3, S, S) -> (N, 3, size, size): per-sample random crop (area fraction U(scale_min, 1), aspect ratio
    log-uniform in [3/4, 4/3], clipped to the image) resized bilinearly, and a horizontal flip with p = 0.5."""
    n = x.shape[0]
    area = torch.empty(n).uniform_(scale_min, 1.0, generator=generator)
    log_ratio = torch.empty(n).uniform_(math.log(3 / 4), math.log(4 / 3), generator=generator)
    w = torch.sqrt(area * torch.exp(log_ratio)).clamp(max=1.0)  # fractions of the side
    h = torch.sqrt(area / torch.exp(log_ratio)).clamp(max=1.0)
    cx = (torch.rand(n, generator=generator) * (1 - w) + w / 2) * 2 - 1  # centres in [-1, 1] coordinates
    cy = (torch.rand(n, generator=generator) * (1 - h) + h / 2) * 2 - 1
    flip = torch.where(torch.rand(n, generator=generator) < 0.5, -1.0, 1.0)
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0], theta[:, 0, 2] = w * flip, cx
    theta[:, 1, 1], theta[:, 1, 2] = h, cy
    grid = F.affine_grid(theta, [n, 3, size, size], align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """timm's add_weight_decay, as MAE uses it: no decay on 1-D parameters (biases, norms)."""
    decay: list[torch.nn.Parameter] = []
    no_decay: list[torch.nn.Parameter] = []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (no_decay if p.ndim <= 1 or name.endswith(".bias") else decay).append(p)
    return [{"params": no_decay, "weight_decay": 0.0}, {"params": decay, "weight_decay": weight_decay}]


def to_images(bank: torch.Tensor) -> torch.Tensor:
    """bank: (N, S, S, 3) uint8 -> (N, 3, S, S) float in [0, 1]."""
    return bank.permute(0, 3, 1, 2).float().div_(255.0)


def denormalize(x: torch.Tensor) -> torch.Tensor:
    """ImageNet-normalised (N, 3, H, W) -> uint8 (N, H, W, 3)."""
    mean = torch.tensor(IMAGENET_MEAN)[:, None, None]
    std = torch.tensor(IMAGENET_STD)[:, None, None]
    return ((x * std + mean).clamp(0, 1) * 255).round().byte().permute(0, 2, 3, 1)


@torch.no_grad()
def reconstruct(model: MaskedAutoencoderViT, imgs: torch.Tensor, seed: int):
    """imgs: (N, 3, H, W) normalised -> loss, and uint8 (N, H, W, 3) original, masked, reconstruction.

    With norm_pix_loss the prediction is in per-patch normalised units; it is shown with each patch's own mean
    and variance restored, and visible patches are pasted from the original (as MAE's visualisation does)."""
    model.eval()
    loss, pred, mask = model(imgs, generator=torch.Generator().manual_seed(seed))
    model.train()
    target = model.patchify(imgs)
    if model.config.norm_pix_loss:
        mean, var = target.mean(-1, keepdim=True), target.var(-1, keepdim=True)
        pred = pred * (var + 1.0e-6) ** 0.5 + mean
    m = mask[:, :, None]
    recon = model.unpatchify(target * (1 - m) + pred * m)
    removed = model.unpatchify(m.expand_as(target))[:, 0] > 0.5  # (N, H, W)
    original = denormalize(imgs)
    masked = original.clone()
    masked[removed] = 127
    return float(loss), original, masked, denormalize(recon)


def save_reconstructions(path: Path, original, masked, recon, scale: int = 3) -> None:
    """One row per image: original | masked | reconstruction, upscaled for viewing."""
    rows = [
        np.concatenate(
            [o, np.full((o.shape[0], 2, 3), 255, np.uint8), m, np.full((o.shape[0], 2, 3), 255, np.uint8), r], axis=1
        )
        for o, m, r in zip(original.numpy(), masked.numpy(), recon.numpy(), strict=True)
    ]
    grid = np.concatenate([np.pad(r, ((1, 1), (0, 0), (0, 0)), constant_values=255) for r in rows], axis=0)
    Image.fromarray(grid).resize((grid.shape[1] * scale, grid.shape[0] * scale), Image.Resampling.NEAREST).save(path)


def save_assignment_maps(path: Path, original: torch.Tensor, labels: torch.Tensor, scale: int = 3) -> None:
    """One row per image: original | its patches coloured by their most likely prototype (the revisit paper's
    Fig. 1d style). original: (N, H, W, 3) uint8, labels: (N, g, g) prototype indices; colours are fixed per
    prototype (a seeded palette), so maps of one run compare across checkpoints."""
    palette = np.random.default_rng(0).integers(40, 256, (int(labels.max()) + 1, 3), dtype=np.uint8)
    h = original.shape[1]
    g = labels.shape[1]
    rows = []
    for o, lab in zip(original.numpy(), labels.numpy(), strict=True):
        colours = np.repeat(np.repeat(palette[lab], h // g, axis=0), h // g, axis=1)
        rows.append(np.concatenate([o, np.full((h, 2, 3), 255, np.uint8), colours], axis=1))
    grid = np.concatenate([np.pad(r, ((1, 1), (0, 0), (0, 0)), constant_values=255) for r in rows], axis=0)
    Image.fromarray(grid).resize((grid.shape[1] * scale, grid.shape[0] * scale), Image.Resampling.NEAREST).save(path)


LOSS_LABELS = {"mae": "MSE on masked patches (norm. pixels)", "slotmim": "SlotMIM loss (Eq. 5)"}
"""The loss curve's y-axis label, per method."""


def save_loss_curve(path: Path, metrics: list[dict], ylabel: str = LOSS_LABELS["mae"]) -> None:
    train = [m for m in metrics if "loss" in m]
    held = [m for m in metrics if "holdout_loss" in m]
    fig, ax = plt.subplots(figsize=(7, 4))
    steps = np.array([m["step"] for m in train])
    losses = np.array([m["loss"] for m in train])
    ax.plot(steps, losses, alpha=0.3, label="train (per step)")
    if len(losses) >= 20:
        k = 20
        ax.plot(steps[k - 1 :], np.convolve(losses, np.ones(k) / k, mode="valid"), label=f"train ({k}-step mean)")
    if held:
        ax.plot([m["step"] for m in held], [m["holdout_loss"] for m in held], "o-", label="held-out")
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def save_checkpoint(out: Path, model, optimizer, meta: dict) -> None:
    """Model and AdamW state as safetensors, everything else as JSON; each written to a temporary file first."""
    tensors = {f"model.{k}": v.detach().contiguous() for k, v in model.state_dict().items()}
    opt = optimizer.state_dict()
    for idx, state in opt["state"].items():
        for key, value in state.items():
            tensors[f"optim.{idx}.{key}"] = torch.as_tensor(value).contiguous()
    meta = dict(meta, optimizer_param_groups=opt["param_groups"])
    save_file(tensors, str(out / "checkpoint.safetensors.tmp"))
    (out / "checkpoint.json.tmp").write_text(json.dumps(meta, indent=1))
    os.replace(out / "checkpoint.safetensors.tmp", out / "checkpoint.safetensors")
    os.replace(out / "checkpoint.json.tmp", out / "checkpoint.json")


def load_checkpoint(out: Path, model, optimizer) -> dict:
    """Restores model and optimiser in place; returns the checkpoint's JSON."""
    meta = json.loads((out / "checkpoint.json").read_text())
    tensors = load_file(str(out / "checkpoint.safetensors"))
    model.load_state_dict({k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")})
    state: dict[int, dict] = {}
    for name, value in tensors.items():
        if name.startswith("optim."):
            _, idx, key = name.split(".", 2)
            state.setdefault(int(idx), {})[key] = value
    optimizer.load_state_dict({"state": state, "param_groups": meta["optimizer_param_groups"]})
    return meta


def export_encoder(out: Path, model: MaskedAutoencoderViT | SlotMIM, dtype: str, manifest: dict) -> None:
    """encoder.safetensors (timm layout) + encoder.json (manifest with 'vit_config', read by load_encoder)."""
    torch_dtype = {"fp16": torch.float16, "fp32": torch.float32}[dtype]
    tensors = {k: v.detach().to(torch_dtype).contiguous() for k, v in model.encoder.state_dict().items()}
    save_file(tensors, str(out / "encoder.safetensors"))
    (out / "encoder.json").write_text(
        json.dumps(dict(manifest, vit_config=model.encoder.config.to_dict(), weights_dtype=dtype), indent=1)
    )


def load_bank(cfg: PretrainConfig) -> tuple[np.ndarray, dict[str, int]]:
    """All images of all sources (the data folder's subfolders) as one bank, with per-source counts."""
    root = Path(cfg.data)
    if not root.is_dir():
        raise FileNotFoundError(f"data folder {root} does not exist (deploy/gather_images.sh fills data/images)")
    subfolders = sorted(p for p in root.iterdir() if p.is_dir())
    if not subfolders:
        raise ValueError(f"{root} has no subfolders; each subfolder of it is one image source")
    banks, counts = [], {}
    for folder in subfolders:
        bank = build_image_bank([ImageFolder(folder)], cfg.bank_size)
        banks.append(bank)
        counts[folder.name] = len(bank)
        print(f"[pretrain] {folder.name}: {len(bank)} images", flush=True)
    return np.concatenate(banks), counts


def holdout_indices(counts: list[int], n: int, seed: int) -> np.ndarray:
    """n bank indices drawn evenly from every source (the bank holds the sources one after another)."""
    rng = np.random.default_rng(seed)
    starts = np.cumsum([0] + counts[:-1])
    picks = [
        start + rng.choice(count, min(count, -(-n // len(counts))), replace=False)
        for start, count in zip(starts, counts, strict=True)
    ]
    return np.sort(np.concatenate(picks)[:n]) if n else np.zeros(0, np.int64)


def train(cfg: PretrainConfig, resume: bool = False, command: str = "") -> Path:
    out = Path(cfg.out)
    if resume:
        saved = json.loads((out / "checkpoint.json").read_text())["config"]
        runtime = {k: getattr(cfg, k) for k in RUNTIME_FIELDS}
        cfg = config_from_dict(saved, **runtime)
    elif (out / "checkpoint.json").exists():
        raise FileExistsError(f"{out} already holds a checkpoint: pass --resume to continue it, or another --out")
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)

    bank_np, counts = load_bank(cfg)
    bank = torch.from_numpy(bank_np)
    holdout = holdout_indices(list(counts.values()), cfg.holdout, cfg.seed)
    train_idx = np.setdiff1d(np.arange(len(bank_np)), holdout)
    steps_per_epoch = len(train_idx) // cfg.batch_size
    if steps_per_epoch == 0:
        raise ValueError(f"{len(train_idx)} training images are fewer than one batch of {cfg.batch_size}")
    total_steps = max(1, round(steps_per_epoch * cfg.epochs))

    torch.manual_seed(cfg.seed)
    slotmim = cfg.method == "slotmim"
    model: MaskedAutoencoderViT | SlotMIM = SlotMIM(cfg.slotmim) if slotmim else MaskedAutoencoderViT(cfg.mae)
    size = model.encoder.config.image_size
    optimizer = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=0.0, betas=(0.9, 0.95))
    holdout_raw = to_images(bank[holdout])
    holdout_imgs = normalize(center_crop_resize(holdout_raw, size))

    step, train_seconds, metrics = 0, 0.0, []
    if resume:
        meta = load_checkpoint(out, model, optimizer)
        step, train_seconds = meta["step"], meta["train_seconds"]
        metrics = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line]
        metrics = [m for m in metrics if m["step"] <= step]
        print(f"[pretrain] resumed {out} at step {step}/{total_steps}", flush=True)
    (out / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in metrics))

    manifest = {
        "data": {
            "folder": cfg.data,
            "images_per_source": counts,
            "train_images": len(train_idx),
            "holdout_images": len(holdout),
        },
        "method": cfg.method,
        **({"slotmim_config": cfg.slotmim.to_dict()} if slotmim else {"mae_config": cfg.mae.to_dict()}),
        "pretrain_config": config_to_dict(cfg),
        "command": command,
        "torch": torch.__version__,
    }

    last_saved = step if resume else -1

    def checkpoint(loss_recent: float | None) -> None:
        nonlocal last_saved
        last_saved = step
        if isinstance(model, SlotMIM):
            holdout_loss = slotmim_holdout(model, holdout_raw, holdout_imgs)
        else:
            holdout_loss, original, masked, recon = reconstruct(model, holdout_imgs, seed=cfg.seed)
            save_reconstructions(out / "recon_latest.png", original, masked, recon)
        metrics.append({"step": step, "holdout_loss": holdout_loss})
        with open(out / "metrics.jsonl", "a") as f:
            f.write(json.dumps(metrics[-1]) + "\n")
        save_loss_curve(out / "loss_curve.png", metrics, LOSS_LABELS[cfg.method])
        save_checkpoint(
            out,
            model,
            optimizer,
            {
                "step": step,
                "train_seconds": train_seconds,
                "config": config_to_dict(cfg),
                "vit_config": model.encoder.config.to_dict(),
            },
        )
        export_encoder(
            out,
            model,
            cfg.export_dtype,
            dict(
                manifest,
                steps=step,
                total_steps=total_steps,
                epochs=step / steps_per_epoch,
                final_train_loss=loss_recent,
                final_holdout_loss=holdout_loss,
                training_time_s=round(train_seconds, 1),
                finished=progress() >= 1.0,
            ),
        )
        tqdm.write(
            f"[pretrain] step {step}/{total_steps} epoch {step / steps_per_epoch:.2f} "
            f"loss {loss_recent} held-out {holdout_loss:.4f} time {train_seconds / 60:.1f} min"
        )

    def slotmim_holdout(model: SlotMIM, raw: torch.Tensor, imgs: torch.Tensor) -> float:
        """The loss on held-out images (fixed views and masks, centre untouched) and their assignment map."""
        if len(raw) == 0:
            return float("nan")
        with torch.no_grad():
            batch = make_batch(raw, cfg.slotmim, torch.Generator().manual_seed(cfg.seed), normalize)
            loss, _ = model(batch, teacher_temp_at(cfg.slotmim, progress()), update_center=False)
            grid = model.encoder.config.grid_size
            labels = model.teacher_forward(imgs)[1].argmax(-1).reshape(-1, grid, grid)  # uncentred, as the
            # reference's forward_viz and its active-slot count
        save_assignment_maps(out / "assign_latest.png", denormalize(imgs), labels)
        return float(loss)

    def progress() -> float:
        """Fraction of the schedule done: by steps, or by training time if that is further."""
        by_time = train_seconds / (60 * cfg.time_budget_minutes) if cfg.time_budget_minutes else 0.0
        return max(step / total_steps, by_time)

    def slotmim_step(model: SlotMIM, optimizer, raw: torch.Tensor, gen: torch.Generator):
        """One SlotMIM update: views and masks, loss, per-parameter clipping, prototype freeze, AdamW, EMA."""
        sc, p = cfg.slotmim, progress()
        optimizer.param_groups[1]["weight_decay"] = weight_decay_at(sc, p)  # group 1: the decayed weights
        tau_t = teacher_temp_at(sc, p)
        loss, parts = model(make_batch(raw, sc, gen, normalize), tau_t)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite SlotMIM loss {float(loss)} at step {step}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if sc.clip_grad:
            for param in model.parameters():
                if param.grad is not None:  # the reference clips each parameter's gradient norm on its own
                    torch.nn.utils.clip_grad_norm_([param], sc.clip_grad)
        if p < sc.freeze_prototypes:
            model.prototypes.grad = None
        optimizer.step()
        model.update_teacher(teacher_momentum_at(sc, p))
        parts.update(teacher_temp=tau_t, weight_decay=optimizer.param_groups[1]["weight_decay"])
        return loss, parts

    model.train()
    # The bar counts thousandths of the schedule, so that its ETA holds when the schedule runs on time.
    bar = tqdm(total=1000, unit="‰", dynamic_ncols=True, mininterval=1.0 if sys.stderr.isatty() else 30.0)
    started = time.perf_counter()
    recent: list[float] = []
    bar.update(int(1000 * progress()))
    while progress() < 1.0:
        if cfg.max_minutes and time.perf_counter() - started > 60 * cfg.max_minutes:
            tqdm.write(f"[pretrain] max_minutes {cfg.max_minutes} reached; resume with --resume")
            break
        if cfg.max_steps and step >= cfg.max_steps:
            tqdm.write(f"[pretrain] max_steps {cfg.max_steps} reached; resume with --resume")
            break
        t0 = time.perf_counter()
        epoch, within = divmod(step, steps_per_epoch)
        perm = np.random.default_rng([cfg.seed, epoch]).permutation(train_idx)  # same order after a resume
        idx = perm[within * cfg.batch_size : (within + 1) * cfg.batch_size]
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        lr = lr_at(cfg, cfg.epochs * progress())
        for group in optimizer.param_groups:
            group["lr"] = lr
        parts: dict[str, float] = {}
        if isinstance(model, SlotMIM):
            loss, parts = slotmim_step(model, optimizer, to_images(bank[idx]), gen)
        else:
            imgs = normalize(random_resized_crop(to_images(bank[idx]), size, cfg.crop_scale_min, gen))
            loss, _, _ = model(imgs, generator=gen)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite MAE loss {float(loss)} at step {step}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        step += 1
        dt = time.perf_counter() - t0
        train_seconds += dt
        loss = loss.detach()
        recent = (recent + [float(loss)])[-50:]
        metrics.append(
            {
                "step": step,
                "epoch": round(step / steps_per_epoch, 4),
                "loss": float(loss),
                "lr": lr,
                "img_per_s": round(len(idx) / dt, 1),
                **parts,
            }
        )
        with open(out / "metrics.jsonl", "a") as f:
            f.write(json.dumps(metrics[-1]) + "\n")
        bar.set_postfix(
            step=step, loss=f"{float(loss):.4f}", lr=f"{lr:.2e}", img_s=f"{len(idx) / dt:.0f}", refresh=False
        )
        bar.update(min(int(1000 * progress()), 1000) - bar.n)
        if step % cfg.checkpoint_every == 0 or progress() >= 1.0:
            checkpoint(float(np.mean(recent)))
    bar.close()
    if last_saved != step:
        checkpoint(float(np.mean(recent)) if recent else None)
    return out


def config_to_dict(cfg: PretrainConfig) -> dict:
    return dataclasses.asdict(cfg)


def config_from_dict(d: dict, **overrides) -> PretrainConfig:
    d = dict(d, **overrides)
    return PretrainConfig(
        **dict(d, mae=MAEConfig(**d["mae"]), slotmim=SlotMIMConfig(**d.get("slotmim", {})))
    )  # checkpoints from before --method have neither method nor slotmim: MAE with the defaults


def parse_args(argv: list[str] | None = None) -> tuple[PretrainConfig, bool]:
    parser = argparse.ArgumentParser(
        description="MAE or SlotMIM pre-training of a ViT encoder (learner.vision.pretrain)"
    )
    parser.add_argument("--resume", action="store_true", help="continue the checkpoint in --out")
    taken: set[str] = set()
    owners = (
        ("run", dataclasses.fields(PretrainConfig)),
        ("mae", dataclasses.fields(MAEConfig)),
        ("slotmim", dataclasses.fields(SlotMIMConfig)),
    )
    for owner, fields in owners:
        for f in fields:
            if f.name in ("mae", "slotmim") or f.name in taken:
                continue  # a name two configs share (encoder) is one flag: it sets both
            taken.add(f.name)
            default = f.default
            kind = (lambda s: s.lower() in ("1", "true", "yes")) if isinstance(default, bool) else type(default)
            parser.add_argument(
                "--" + f.name.replace("_", "-"),
                dest=f"{owner}.{f.name}",
                type=kind,
                default=default,
                help=f"(default {default!r})",
            )
    args = vars(parser.parse_args(argv))
    mae = MAEConfig(**{k[4:]: v for k, v in args.items() if k.startswith("mae.")})
    shared = {f.name: getattr(mae, f.name) for f in dataclasses.fields(SlotMIMConfig) if hasattr(mae, f.name)}
    slotmim = SlotMIMConfig(**{k[8:]: v for k, v in args.items() if k.startswith("slotmim.")}, **shared)
    cfg = PretrainConfig(**{k[4:]: v for k, v in args.items() if k.startswith("run.")}, mae=mae, slotmim=slotmim)
    return cfg, args["resume"]


def main(argv: list[str] | None = None) -> None:
    cfg, resume = parse_args(argv)
    command = "python -m learner.vision.pretrain " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    train(cfg, resume=resume, command=command)


if __name__ == "__main__":
    main()
