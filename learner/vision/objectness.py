"""Objectness of a SlotMIM run, the revisit paper's analytic metrics (C.1) that can be computed here, measured on
simulator frames that training never saw:

- active slots per image: the teacher's prototypes that are the most likely one of at least one patch;
- best-prototype Jaccard: for each ground-truth object of a frame (PyBullet's segmentation: table, cube, goal
  marker, cabinet, robot), the Jaccard index of the prototype region that overlaps it best, averaged over all
  objects of all frames (slotmim.best_prototype_jaccard).

The same SlotMIM architecture, untrained (the run's seed), is scored on the same frames beside it, so the figure
says how much of the grouping training made rather than how coarse a patch grid is.

An encoder without prototypes (an MAE, random init, any load_encoder source) is scored the nearest way: each
frame's patch tokens are cut into k clusters by k-means, and each cluster stands for a prototype. The same k-means
runs on a SlotMIM encoder too, so every model of the pre-training data study gets one figure measured alike.

    python -m learner.vision.objectness runs/slotmim [--tasks FrankaReach,KukaPick] [--frames 32]
    python -m learner.vision.objectness default --kmeans 8      # any load_encoder source; prints JSON only

The first writes objectness.json and objectness.png (image | ground truth | prototypes, per row) into the run
directory.
"""

import argparse
import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.torch import load_file

from learner.vision.encoder import FrozenEncoder, load_encoder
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


def kmeans_labels(tokens: torch.Tensor, k: int, gen: torch.Generator, iterations: int = 30) -> torch.Tensor:
    """tokens (L, D) of one image -> (L,) each token's cluster: spherical k-means (cosine, as SlotMIM's prototype
    assignment), initialised by k-means++."""
    x = torch.nn.functional.normalize(tokens.float(), dim=-1)
    centres = x[torch.randint(len(x), (1,), generator=gen)]
    while len(centres) < k:  # k-means++: the next centre far from those chosen, with probability ~ distance
        distance = (1 - x @ centres.T).min(dim=1).values.clamp(min=0)
        centres = torch.cat([centres, x[torch.multinomial(distance + 1e-12, 1, generator=gen)]])
    for _ in range(iterations):
        labels = (x @ centres.T).argmax(dim=1)
        for c in range(k):
            members = x[labels == c]
            if len(members):
                centres[c] = torch.nn.functional.normalize(members.mean(dim=0), dim=0)
    return (x @ centres.T).argmax(dim=1)


def kmeans_objectness(encoder: FrozenEncoder, images: torch.Tensor, masks: torch.Tensor, k: int, seed: int) -> dict:
    """Objectness of any encoder: each frame's patch tokens cut into k clusters by k-means, which stand for its
    prototypes. k is the same for every model, so the Jaccard compares where the regions' borders fall, not how
    many regions a model makes (fewer, larger regions alone raise the best-match Jaccard of the large objects).
    images (N, S, S, 3) uint8 and masks (N, S, S) as labelled_frames gives them."""
    g = encoder.config.grid_size
    tokens = torch.from_numpy(encoder.encode_tokens(images.numpy())[:, 1:])  # the patch tokens, CLS dropped
    gen = torch.Generator().manual_seed(seed)
    labels = torch.stack([kmeans_labels(t, k, gen) for t in tokens]).reshape(-1, g, g)
    return {"kmeans": k, "frames": len(images), **score(labels, masks)}


def measure_kmeans(source: str, cfg: ObjectnessConfig, k: int) -> dict:
    """kmeans_objectness of a load_encoder source on cfg's frames."""
    encoder = load_encoder(source, precision="fp32")
    images, masks = labelled_frames(cfg, encoder.image_size)
    return {"encoder": source, "settings": asdict(cfg), **kmeans_objectness(encoder, images, masks, k, cfg.seed)}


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
    parser.add_argument(
        "run", help="a learner.vision.pretrain --method slotmim run directory; with --kmeans, a load_encoder source"
    )
    parser.add_argument("--kmeans", type=int, default=0, help="score any encoder by k-means of its patch tokens")
    defaults = ObjectnessConfig()
    for f in fields(ObjectnessConfig):
        value = getattr(defaults, f.name)
        parser.add_argument(
            f"--{f.name}",
            type=(lambda s: tuple(s.split(","))) if isinstance(value, tuple) else type(value),
            default=value,
        )
    args = vars(parser.parse_args(argv))
    run, k = args.pop("run"), args.pop("kmeans")
    cfg = ObjectnessConfig(**args)
    print(json.dumps(measure_kmeans(run, cfg, k) if k else measure(Path(run), cfg)))


if __name__ == "__main__":
    main()
