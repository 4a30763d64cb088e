"""What the pre-training data does: MAE and SlotMIM, each at one step budget, on simulator frames only, on real
photos only and on the mix the shipped encoders used, then every model (and the shipped encoders and random init
beside them) scored by the FrankaReach probe and by objectness.

    python -m bench.pretrain_data [--images data/images] [--out runs/pretrain-data] [--steps 200] [--threads 2]

Resumable: a finished run is kept, a cut-off one is resumed, so the command can simply be run again. A data set is a
folder of symlinks to data/images' source subfolders (deploy/gather_images.sh fills them), and each run's epochs
are chosen so that its schedule is exactly --steps long whatever the data set's size. Writes table.md and
results.json into --out and prints one JSON line. Behaviour cloning on the exported encoders is
precontrol-bench-pvm --encoders OUT/<method>-<data>/encoder.safetensors.
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

from bench.machine import cpu_description
from learner.vision.encoder import load_encoder
from learner.vision.image_data import ImageFolder
from learner.vision.loading import PRETRAINED_DIR
from learner.vision.objectness import ObjectnessConfig, kmeans_objectness, labelled_frames
from learner.vision.pretrain import PretrainConfig

SIM_SOURCE = "sim"
"""The subfolder of data/images that holds the simulator frames; every other subfolder is a real photo source."""

METHOD_FLAGS = {
    "mae": ["--method", "mae", "--base-lr", "1e-3"],
    "slotmim": ["--method", "slotmim"],
}
"""The shipped encoders' settings apart from their length (learner/vision/pretrained/*.json, "command")."""

REFERENCES = {
    "shipped MAE": ("default", "encoder.json"),
    "shipped SlotMIM": ("slotmim", "slotmim.json"),
    "random init": ("random", ""),
}
"""Rows scored beside the study's runs: load_encoder source and manifest in learner/vision/pretrained/."""

KMEANS_REGIONS = 6
"""Regions per frame for the k-means objectness of every model: about as many as the shipped SlotMIM's prototypes
make on the same frames (its active slots, docs/results/slotmim.md)."""

WARMUP_FRACTION = 0.05
"""lr warm-up as a fraction of the run: the shipped SlotMIM's 1 of 20 epochs."""


def data_sets(images: Path, out: Path) -> dict[str, list[Path]]:
    """The three data sets as lists of source folders, and a symlink folder for each under out/data."""
    sources = sorted(p for p in images.iterdir() if p.is_dir())
    if not any(p.name == SIM_SOURCE for p in sources) or len(sources) < 2:
        raise FileNotFoundError(
            f"{images} needs a {SIM_SOURCE}/ subfolder and real photo ones: run deploy/gather_images.sh"
        )
    sets = {
        "sim": [p for p in sources if p.name == SIM_SOURCE],
        "real": [p for p in sources if p.name != SIM_SOURCE],
        "mix": sources,
    }
    for name, folders in sets.items():
        folder = out / "data" / name
        folder.mkdir(parents=True, exist_ok=True)
        for source in folders:
            link = folder / source.name
            if not link.exists():
                link.symlink_to(source.resolve(), target_is_directory=True)
    return sets


def epochs_for(folders: list[Path], steps: int) -> float:
    """Epochs whose schedule is `steps` long on these folders at PretrainConfig's batch size and hold-out (as
    learner.vision.pretrain.train counts steps per epoch)."""
    n = sum(len(ImageFolder(f).paths()) for f in folders)
    run = PretrainConfig()
    batch = run.batch_size
    per_epoch = (n - run.holdout) // batch
    if per_epoch < 1:
        raise ValueError(f"{n} images in {[str(f) for f in folders]} are fewer than one batch of {batch}")
    return steps / per_epoch


def pretrain(run: Path, data: Path, method: str, epochs: float, threads: int) -> dict:
    """Runs (or resumes, or skips when finished) one pre-training; returns its encoder.json manifest."""
    manifest = run / "encoder.json"
    if manifest.exists() and json.loads(manifest.read_text()).get("finished"):
        return json.loads(manifest.read_text())
    cmd = [sys.executable, "-m", "learner.vision.pretrain", "--out", str(run), "--threads", str(threads)]
    if (run / "checkpoint.json").exists():
        cmd.append("--resume")
    else:
        warmup = epochs * WARMUP_FRACTION
        cmd += ["--data", str(data), *METHOD_FLAGS[method], "--epochs", f"{epochs:.6f}"]
        cmd += ["--warmup-epochs", f"{warmup:.6f}", "--checkpoint-every", "50"]
    print(f"[pretrain_data] {' '.join(cmd)}", flush=True)
    subprocess.run(cmd, check=True)
    return json.loads(manifest.read_text())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=Path, default=Path("data/images"))
    parser.add_argument("--out", type=Path, default=Path("runs/pretrain-data"))
    parser.add_argument("--steps", type=int, default=200, help="every run's step budget")
    parser.add_argument("--methods", default="mae,slotmim")
    parser.add_argument("--data", default="sim,real,mix")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--frames", type=Path, default=Path("runs/probe/frames_reach_800.npz"), help="probe frames")
    args = parser.parse_args(argv)

    sets = data_sets(args.images, args.out)
    runs: dict[str, dict] = {}
    for method in args.methods.split(","):
        for name in args.data.split(","):
            run = args.out / f"{method}-{name}"
            manifest = pretrain(run, args.out / "data" / name, method, epochs_for(sets[name], args.steps), args.threads)
            runs[run.name] = {
                "method": method,
                "data": name,
                "source": str(run / "encoder.safetensors"),
                "images": manifest["data"]["images_per_source"],
                "steps": manifest["steps"],
                "epochs": round(manifest["epochs"], 3),
                "training_time_s": round(manifest["training_time_s"]),
                "final_holdout_loss": manifest["final_holdout_loss"],
            }

    for name, (source, manifest_file) in REFERENCES.items():
        manifest = json.loads((PRETRAINED_DIR / manifest_file).read_text()) if manifest_file else {}
        runs[name] = {
            "method": manifest.get("method", "mae") if manifest else "-",
            "data": "mix (shipped)" if manifest else "-",
            "source": source,
            "images": manifest["data"]["images_per_source"] if manifest else {},
            "steps": manifest.get("steps", 0),
            "training_time_s": round(manifest.get("training_time_s", 0)),
        }
        if "objectness" in manifest:
            runs[name]["objectness"] = {k: manifest["objectness"][k] for k in ("trained", "untrained", "frames")}

    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    scores = probe(args.out / "probe", [entry["source"] for entry in runs.values()], args.frames, env)
    frames: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}  # labelled frames by image size, rendered once
    objectness_cfg = ObjectnessConfig()
    for name, entry in runs.items():
        entry["probe_r2"] = {t: v["r2"] for t, v in scores[entry["source"]].items()}
        encoder = load_encoder(entry["source"], precision="fp32")
        if encoder.image_size not in frames:
            frames[encoder.image_size] = labelled_frames(objectness_cfg, encoder.image_size)
        kmeans = kmeans_objectness(encoder, *frames[encoder.image_size], KMEANS_REGIONS, objectness_cfg.seed)
        entry["kmeans_objectness"] = {k: kmeans[k] for k in ("jaccard", "active_slots", "frames")}
        if entry["method"] == "slotmim" and "objectness" not in entry:
            cmd = [sys.executable, "-m", "learner.vision.objectness", str(args.out / name)]
            subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
            objectness = json.loads((args.out / name / "objectness.json").read_text())
            entry["objectness"] = {k: objectness[k] for k in ("trained", "untrained", "frames")}

    result = {
        "bench": "pretrain_data",
        "steps": args.steps,
        "batch_size": PretrainConfig().batch_size,
        "kmeans_regions": KMEANS_REGIONS,
        "runs": runs,
        "scoring_seconds": round(time.perf_counter() - started),
        "machine": cpu_description(),
        "command": "python -m bench.pretrain_data " + " ".join(argv if argv is not None else sys.argv[1:]),
    }
    (args.out / "results.json").write_text(json.dumps(result, indent=1))
    (args.out / "table.md").write_text(table(result))
    print(json.dumps(result))


def probe(out: Path, sources: list[str], frames: Path, env: dict) -> dict[str, dict]:
    """learner.benchmark.probe's results for these encoders, from out/probe.json when it already holds them all."""
    done = out / "probe.json"
    if not (done.exists() and set(sources) <= set(json.loads(done.read_text())["results"])):
        cmd = [sys.executable, "-m", "learner.benchmark.probe", "--encoders", ",".join(sources)]
        subprocess.run(cmd + ["--frames", str(frames), "--out", str(out)], check=True, env=env)
    return json.loads(done.read_text())["results"]


def table(result: dict) -> str:
    """Markdown: one row per model, probe R² per target, objectness, training time."""
    lines = [
        f"Every study run {result['steps']} steps of batch {result['batch_size']} (the shipped encoders' rows: their "
        "own runs). Probe: FrankaReach ridge test R². k-means Jaccard: each frame's patch tokens cut into "
        f"{result['kmeans_regions']} regions by k-means, best-region Jaccard against the simulator's object masks; "
        "prototype Jaccard and active slots: SlotMIM's own teacher prototypes (untrained model in brackets).",
        "",
        "| model | method | data | images | steps | R² goal | R² goal-hand | R² hand | k-means Jaccard | "
        "prototype Jaccard | active slots | minutes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, entry in result["runs"].items():
        r2 = entry["probe_r2"]
        obj = entry.get("objectness")
        jac = f"{obj['trained']['jaccard']:.3f} ({obj['untrained']['jaccard']:.3f})" if obj else "-"
        slots = f"{obj['trained']['active_slots']:.1f} ({obj['untrained']['active_slots']:.1f})" if obj else "-"
        minutes = f"{entry['training_time_s'] / 60:.1f}" if entry["training_time_s"] else "-"
        lines.append(
            f"| {name} | {entry['method']} | {entry['data']} | {sum(entry['images'].values()) or '-'} | "
            f"{entry['steps'] or '-'} | {r2['goal']:.3f} | {r2['goal_minus_hand']:.3f} | {r2['hand']:.3f} | "
            f"{entry['kmeans_objectness']['jaccard']:.3f} | {jac} | {slots} | {minutes} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
