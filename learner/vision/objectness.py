"""Objectness of a SlotMIM run, the revisit paper's analytic metrics (C.1) that can be computed here, measured on
simulator frames that training never saw:

- active slots per image: the teacher's prototypes that are the most likely one of at least one patch;
- best-prototype Jaccard: for each ground-truth object of a frame (PyBullet's segmentation: table, cube, goal
  marker, cabinet, robot), the Jaccard index of the prototype region that overlaps it best, averaged over all
  objects of all frames (slotmim.best_prototype_jaccard).

The same SlotMIM architecture, untrained (the run's seed), is scored on the same frames beside it, so the figure
says how much of the grouping training made rather than how coarse a patch grid is.

    python -m learner.vision.objectness runs/slotmim [--tasks FrankaReach,KukaPick] [--frames 32]

Writes objectness.json and objectness.png (image | ground truth | prototypes, per row) into the run directory.
"""

import argparse
import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file

from learner.vision.image_data import SimFrames
from learner.vision.preprocess import center_crop_resize, normalize
from learner.vision.pretrain import config_from_dict, to_images
from learner.vision.slotmim import SlotMIM, best_prototype_jaccard


@dataclass(frozen=True)
class ObjectnessConfig:
    """Which frames score a run."""

    tasks: tuple[str, ...] = ("FrankaReach", "FrankaCabinet", "FrankaPick", "KukaReach", "KukaCabinet", "KukaPick")
    """Simulator tasks whose wrist frames are scored (Move shows what Pick shows)."""
    frames: int = 32
    """Frames per task."""
    seed: int = 1234
    """Seed of the frames' motions, colours and lights; not image_data's default 0, which made training's."""


def load_slotmim(run: Path) -> tuple[SlotMIM, int]:
    """The SlotMIM model (student, teacher, centre) of a learner.vision.pretrain run directory, and its seed."""
    meta_path = run / "checkpoint.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{run} holds no pre-training checkpoint (checkpoint.json)")
    cfg = config_from_dict(json.loads(meta_path.read_text())["config"])
    if cfg.method != "slotmim":
        raise ValueError(f"{run} is a {cfg.method!r} run; objectness needs SlotMIM's prototypes")
    model = SlotMIM(cfg.slotmim)
    tensors = load_file(str(run / "checkpoint.safetensors"))
    model.load_state_dict({k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")})
    return model.eval(), cfg.seed


def labelled_frames(cfg: ObjectnessConfig, image_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """-> images (N, S, S, 3) uint8 and object masks (N, S, S) int64 (0 = floor or nothing), N = tasks x frames."""
    images, masks = [], []
    for task in cfg.tasks:
        for image, mask in SimFrames(task, cfg.frames, image_size, seed=cfg.seed).labelled():
            images.append(image)
            masks.append(mask)
    return torch.from_numpy(np.stack(images)), torch.from_numpy(np.stack(masks))


@torch.no_grad()
def prototype_labels(model: SlotMIM, images: torch.Tensor) -> torch.Tensor:
    """images (N, S, S, 3) uint8 -> (N, g, g) each patch's most likely teacher prototype (uncentred, as the
    training's active-slot count and held-out maps)."""
    x = normalize(center_crop_resize(to_images(images), model.encoder.config.image_size))
    g = model.encoder.config.grid_size
    return model.teacher_forward(x)[1].argmax(-1).reshape(-1, g, g)


def score(labels: torch.Tensor, masks: torch.Tensor) -> dict[str, float]:
    """labels (N, g, g), masks (N, S, S) -> best-prototype Jaccard and mean active slots per image."""
    return {
        "jaccard": best_prototype_jaccard(labels, masks),
        "active_slots": float(np.mean([len(image_labels.unique()) for image_labels in labels])),
    }


def save_figure(path: Path, images: torch.Tensor, masks: torch.Tensor, labels: torch.Tensor, rows: int = 8) -> None:
    """Rows of image | ground-truth objects (floor dark) | patches coloured by prototype, frames spread over all
    tasks. images (N, S, S, 3) uint8, masks (N, S, S), labels (N, g, g)."""
    rng = np.random.default_rng(0)
    objects = rng.integers(40, 256, (int(masks.max()) + 1, 3), dtype=np.uint8)
    objects[0] = 30
    prototypes = rng.integers(40, 256, (int(labels.max()) + 1, 3), dtype=np.uint8)
    s, g = images.shape[1], labels.shape[1]
    gap = np.full((s, 2, 3), 255, np.uint8)
    lines = []
    for i in np.linspace(0, len(images) - 1, min(rows, len(images))).round().astype(int):
        regions = np.repeat(np.repeat(prototypes[labels[i].numpy()], s // g, axis=0), s // g, axis=1)
        line = np.concatenate([images[i].numpy(), gap, objects[masks[i].numpy()], gap, regions], axis=1)
        lines.append(np.pad(line, ((1, 1), (0, 0), (0, 0)), constant_values=255))
    grid = np.concatenate(lines, axis=0)
    Image.fromarray(grid).resize((grid.shape[1] * 3, grid.shape[0] * 3), Image.Resampling.NEAREST).save(path)


def measure(run: Path, cfg: ObjectnessConfig) -> dict:
    """Scores the run's teacher and the untrained model on the same frames; writes objectness.json and .png."""
    model, seed = load_slotmim(run)
    images, masks = labelled_frames(cfg, model.encoder.config.image_size)
    labels = prototype_labels(model, images)
    torch.manual_seed(seed)  # the untrained model is the one this run started from
    untrained = SlotMIM(model.config).eval()
    result = {
        "run": str(run),
        "step": json.loads((run / "checkpoint.json").read_text())["step"],
        "frames": len(images),
        "settings": asdict(cfg),
        "trained": score(labels, masks),
        "untrained": score(prototype_labels(untrained, images), masks),
        "objects_per_frame": float(np.mean([len(m.unique()) - int(bool((m == 0).any())) for m in masks])),
    }
    (run / "objectness.json").write_text(json.dumps(result, indent=1))
    save_figure(run / "objectness.png", images, masks, labels)
    return result


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="SlotMIM objectness on simulator frames (learner.vision.objectness)")
    parser.add_argument("run", type=Path, help="a learner.vision.pretrain --method slotmim run directory")
    defaults = ObjectnessConfig()
    for f in fields(ObjectnessConfig):
        value = getattr(defaults, f.name)
        parser.add_argument(
            f"--{f.name}",
            type=(lambda s: tuple(s.split(","))) if isinstance(value, tuple) else type(value),
            default=value,
        )
    args = vars(parser.parse_args(argv))
    run = args.pop("run")
    print(json.dumps(measure(run, ObjectnessConfig(**args))))


if __name__ == "__main__":
    main()
