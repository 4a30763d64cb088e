"""SlotMIM pre-training throughput against MAE's on the same ViT, side by side in one run, and where SlotMIM's time
goes (augmentation and masks, student backbone + projector forward/backward for both views, teacher forward for
both views, the rest: slots, predictor, losses and their backward, AdamW and the EMA update).

    python -m bench.slotmim_speed [--encoder vit_tiny_d6_patch8_64] [--batch 128] [--steps 4] [--threads 1]
Prints one JSON line. MAE's figure comes from bench/mae_speed.py's train_step_seconds (its default decoder).
"""

import argparse
import json
import statistics
import time

import torch

from bench.machine import cpu_description
from bench.mae_speed import train_step_seconds
from learner.vision.mae import MAEConfig
from learner.vision.preprocess import normalize
from learner.vision.pretrain import param_groups
from learner.vision.slotmim import SlotMIM, SlotMIMConfig, make_batch


def slotmim_step_seconds(config: SlotMIMConfig, batch: int, steps: int) -> dict[str, float]:
    """Median seconds of one SlotMIM update and of its parts, after one warm-up step."""
    torch.manual_seed(0)
    model = SlotMIM(config)
    optimizer = torch.optim.AdamW(param_groups(model, 0.04), lr=1e-4, betas=(0.9, 0.95))
    raw = torch.rand(batch, 3, 96, 96)
    parts: dict[str, list[float]] = {k: [] for k in ("step", "augment", "student_fwd_bwd", "teacher_fwd")}
    for i in range(steps + 1):
        gen = torch.Generator().manual_seed(i)
        t0 = time.perf_counter()
        b = make_batch(raw, config, gen, normalize)
        t1 = time.perf_counter()
        loss, _ = model(b, 0.04)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        model.update_teacher(0.99)
        t2 = time.perf_counter()
        # the parts on their own: the student's backbone and projector on both views (forward + backward of a
        # stand-in loss), then the teacher's forward on both views
        za, sa = model.student_forward(b.view_a, b.mask_a)
        zb, sb = model.student_forward(b.view_b, b.mask_b)
        (za.sum() + zb.sum() + sa.sum() + sb.sum()).backward()
        t3 = time.perf_counter()
        model.teacher_forward(b.view_a)
        model.teacher_forward(b.view_b)
        t4 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        if i >= 1:
            parts["augment"].append(t1 - t0)
            parts["step"].append(t2 - t0)
            parts["student_fwd_bwd"].append(t3 - t2)
            parts["teacher_fwd"].append(t4 - t3)
    out = {k: statistics.median(v) for k, v in parts.items()}
    out["rest"] = out["step"] - out["augment"] - out["student_fwd_bwd"] - out["teacher_fwd"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--encoder", default=SlotMIMConfig().encoder)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    mae_s = train_step_seconds(MAEConfig(encoder=args.encoder), args.batch, args.steps)
    slot = slotmim_step_seconds(SlotMIMConfig(encoder=args.encoder), args.batch, args.steps)
    print(
        json.dumps(
            {
                "bench": "slotmim_speed",
                "encoder": args.encoder,
                "batch": args.batch,
                "threads": args.threads,
                "cpu": cpu_description(),
                "torch": torch.__version__,
                "mae": {"images_per_s": round(args.batch / mae_s, 1), "step_s": round(mae_s, 3)},
                "slotmim": {
                    "images_per_s": round(args.batch / slot["step"], 1),
                    "step_s": round(slot["step"], 3),
                    "parts_s": {k: round(v, 3) for k, v in slot.items() if k != "step"},
                    "parts_fraction": {k: round(v / slot["step"], 3) for k, v in slot.items() if k != "step"},
                },
                "slotmim_config": SlotMIMConfig(encoder=args.encoder).to_dict(),
            }
        )
    )


if __name__ == "__main__":
    main()
