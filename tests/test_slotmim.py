"""SlotMIM: assignments, the EMA teacher, the masked-patch loss, schedules, exact resume, and a short training run
on simulator frames whose encoder loads through learner.vision.loading / learner.vision.encoder."""

import json

import numpy as np
import pytest
import torch
from image_folders import write_gradient_images
from PIL import Image
from safetensors.torch import load_file

from learner.vision.encoder import load_encoder
from learner.vision.image_data import SimFrames, write_images
from learner.vision.loading import PRETRAINED_DIR, SHIPPED, load_vit
from learner.vision.preprocess import normalize
from learner.vision.pretrain import PretrainConfig, load_checkpoint, lr_at, main, param_groups, to_images
from learner.vision.slotmim import (
    SlotMIM,
    SlotMIMConfig,
    active_slots,
    best_prototype_jaccard,
    block_masks,
    make_batch,
    masked_patch_loss,
    overlap_grids,
    random_boxes,
    slot_contrastive_loss,
    teacher_momentum_at,
    teacher_temp_at,
    weight_decay_at,
)

# The smallest named encoder and narrow heads keep these fast: 16 patches of a 64 px image.
CFG = SlotMIMConfig(encoder="vit_tiny_patch16_64", num_prototypes=16, projector_hidden=64, predictor_hidden=64)
TINY = [
    "--method",
    "slotmim",
    "--encoder",
    "vit_tiny_patch16_64",
    "--num-prototypes",
    "16",
    "--projector-hidden",
    "64",
    "--predictor-hidden",
    "64",
    "--threads",
    "1",
]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return SlotMIM(CFG)


def batch_of(n: int, seed: int = 0):
    images = torch.rand(n, 3, 80, 80, generator=torch.Generator().manual_seed(seed))
    return make_batch(images, CFG, torch.Generator().manual_seed(seed), normalize)


def test_assignments_sum_to_one(model):
    imgs = normalize(torch.rand(3, 3, 64, 64))
    for temp in (0.04, 0.07):
        a = model.assignments(imgs, temp)
        assert a.shape == (3, 16, 16) and a.min() >= 0
        assert torch.allclose(a.sum(-1), torch.ones(3, 16), atol=1e-6)
    # the centre shifts the assignment but keeps it a distribution
    model.center.fill_(0.0)
    model.center[0, 0] = 0.5
    assert torch.allclose(model.assignments(imgs).sum(-1), torch.ones(3, 16), atol=1e-6)
    model.center.zero_()


def test_teacher_gets_no_gradient_and_moves_only_by_ema():
    torch.manual_seed(1)
    m = SlotMIM(CFG)
    teacher = [t.detach().clone() for t in m.teacher_parameters()]
    student = [s for _, s in m.teacher_student_pairs()]
    opt = torch.optim.AdamW(param_groups(m, 0.04), lr=1e-2)
    loss, _ = m(batch_of(4), 0.04)
    loss.backward()
    assert all(not t.requires_grad and t.grad is None for t in m.teacher_parameters())
    assert any(s.grad is not None and s.grad.abs().sum() > 0 for s in student)
    assert not any(t is s for t, s in m.teacher_student_pairs())
    opt.step()
    assert all(torch.equal(t, t0) for t, t0 in zip(m.teacher_parameters(), teacher, strict=True))
    assert any(not torch.equal(s, t0) for s, t0 in zip(student, teacher, strict=True))
    m.update_teacher(0.9)
    for t, t0, s in zip(m.teacher_parameters(), teacher, student, strict=True):
        assert torch.allclose(t, 0.9 * t0 + 0.1 * s.detach(), atol=1e-7)


def test_masked_patch_loss_uses_masked_patches_only():
    g = torch.Generator().manual_seed(0)
    s, t = torch.randn(4, 16, 16, generator=g), torch.randn(4, 16, 16, generator=g)
    mask = block_masks(4, 4, CFG, g)
    assert mask.any(1).all() and (~mask).any(1).all()
    center = torch.zeros(1, 16)
    loss = masked_patch_loss(s, t, mask, center, 0.1, 0.04)
    changed = s.clone()
    changed[~mask] += torch.randn(int((~mask).sum()), 16, generator=g) * 5  # the student's unmasked outputs
    assert torch.equal(masked_patch_loss(changed, t, mask, center, 0.1, 0.04), loss)
    changed[mask] += torch.randn(int(mask.sum()), 16, generator=g) * 5
    assert not torch.allclose(masked_patch_loss(changed, t, mask, center, 0.1, 0.04), loss)


def test_best_prototype_jaccard():
    labels = torch.zeros(1, 4, 4, dtype=torch.long)
    labels[0, :2, :2] = 3  # prototype 3 covers the top-left quarter
    objects = torch.zeros(1, 8, 8, dtype=torch.long)
    objects[0, :4, :4] = 1  # exactly that quarter
    assert best_prototype_jaccard(labels, objects) == 1.0
    objects[0, :4, :6] = 1  # wider: 16 of 24 pixels
    assert best_prototype_jaccard(labels, objects) == pytest.approx(16 / 24)
    assert np.isnan(best_prototype_jaccard(labels, torch.zeros(1, 8, 8, dtype=torch.long)))
    with pytest.raises(ValueError, match="multiple"):
        best_prototype_jaccard(labels, torch.zeros(1, 7, 7, dtype=torch.long))


def test_kmeans_regions_split_tokens_by_direction():
    from learner.vision.objectness import kmeans_labels

    g = torch.Generator().manual_seed(0)
    left, right = torch.zeros(8), torch.zeros(8)
    left[0], right[1] = 1.0, 1.0
    tokens = torch.cat(
        [left + 0.05 * torch.randn(10, 8, generator=g), 3 * right + 0.05 * torch.randn(6, 8, generator=g)]
    )
    labels = kmeans_labels(tokens, 2, torch.Generator().manual_seed(1))
    assert len(labels[:10].unique()) == 1 and len(labels[10:].unique()) == 1 and labels[0] != labels[10]
    assert len(kmeans_labels(tokens, 4, torch.Generator().manual_seed(1)).unique()) == 4  # k regions, none empty


def test_block_masks_ratio_range():
    masks = block_masks(200, 8, SlotMIMConfig(), torch.Generator().manual_seed(0))
    frac = masks.float().mean(1)
    assert masks.shape == (200, 64)
    assert frac.min() >= 0.05 and frac.max() <= 0.5 + 1e-9 and frac.std() > 0.05


def test_overlap_alignment_and_slot_contrast():
    # a view and its mirror image: aligned grids sample the same source points
    boxes = random_boxes(3, 0.3, torch.Generator().manual_seed(0))
    mirror = type(boxes)(boxes.cx, boxes.cy, boxes.w, boxes.h, -boxes.flip)
    ga, gb, valid = overlap_grids(boxes, mirror, 4)
    assert valid.all() and torch.allclose(ga[..., 0], -gb[..., 0]) and torch.allclose(ga[..., 1], gb[..., 1])
    # slot InfoNCE: keys equal to the queries give a lower loss than shuffled keys
    q = torch.randn(2, 16, 8, generator=torch.Generator().manual_seed(0))
    act = active_slots(torch.randn(2, 16, 16, generator=torch.Generator().manual_seed(1)))
    same = slot_contrastive_loss(q, q, act, act, 0.2)
    shuffled = slot_contrastive_loss(q, q.flip(1), act, act, 0.2)
    assert same < shuffled


def test_schedules_at_their_endpoints():
    cfg = SlotMIMConfig()
    assert teacher_temp_at(cfg, 0.0) == pytest.approx(0.04)
    assert teacher_temp_at(cfg, cfg.teacher_temp_warmup) == pytest.approx(0.07)
    assert teacher_temp_at(cfg, 1.0) == pytest.approx(0.07)
    assert 0.04 < teacher_temp_at(cfg, cfg.teacher_temp_warmup / 2) < 0.07
    assert cfg.student_temp == 0.1
    assert weight_decay_at(cfg, 0.0) == pytest.approx(0.04) and weight_decay_at(cfg, 1.0) == pytest.approx(0.4)
    assert teacher_momentum_at(cfg, 0.0) == pytest.approx(0.99) and teacher_momentum_at(cfg, 1.0) == 1.0
    run = PretrainConfig(method="slotmim", epochs=20, warmup_epochs=1, batch_size=512)
    assert lr_at(run, 0) == 0 and lr_at(run, 1) == pytest.approx(1.5e-4 * 2) and lr_at(run, 20) == pytest.approx(0)
    with pytest.raises(ValueError, match="method must be one of"):
        PretrainConfig(method="dino")


def test_checkpoint_resumes_exactly(tmp_path):
    write_gradient_images(tmp_path / "data", 10)
    common = TINY + ["--data", str(tmp_path / "data"), "--epochs", "3", "--batch-size", "8", "--holdout", "4"]
    common += ["--bank-size", "72", "--checkpoint-every", "100"]
    main(common + ["--out", str(tmp_path / "straight")])
    main(common + ["--out", str(tmp_path / "split"), "--max-steps", "3"])
    assert json.loads((tmp_path / "split" / "checkpoint.json").read_text())["step"] == 3
    main(common + ["--out", str(tmp_path / "split"), "--resume"])
    a = load_file(str(tmp_path / "straight" / "checkpoint.safetensors"))
    b = load_file(str(tmp_path / "split" / "checkpoint.safetensors"))
    assert a.keys() == b.keys() and any(k.startswith("model.student.") for k in a) and "model.center" in a
    assert any(k.startswith("optim.") for k in a)
    worst = max(float((a[k].float() - b[k].float()).abs().max()) for k in a)
    assert worst <= 1e-6, worst
    losses = [
        [json.loads(line) for line in (tmp_path / run / "metrics.jsonl").read_text().splitlines()]
        for run in ("straight", "split")
    ]
    train = [[m["loss"] for m in ms if "loss" in m] for ms in losses]
    assert len(train[0]) == 6 and train[0] == pytest.approx(train[1], abs=1e-6)


def test_training_on_sim_frames_lowers_the_loss_and_the_encoder_loads(tmp_path):
    data = tmp_path / "data"
    write_images(SimFrames("FrankaReach", num_frames=24, image_size=80, every=3, seed=4), data / "sim", "reach")
    run = tmp_path / "run"
    args = TINY + ["--data", str(data), "--out", str(run), "--epochs", "12", "--batch-size", "8", "--holdout", "4"]
    args += ["--bank-size", "80", "--base-lr", "0.1", "--warmup-epochs", "0.5", "--checkpoint-every", "1000"]
    main(args + ["--max-steps", "0", "--max-minutes", "1e-9"])  # stops at once, after the step-0 checkpoint

    cfg = SlotMIMConfig(**json.loads((run / "encoder.json").read_text())["slotmim_config"])
    from learner.vision.pretrain import load_bank

    bank = torch.from_numpy(load_bank(PretrainConfig(data=str(data), bank_size=80))[0])
    fixed = make_batch(to_images(bank[:16]), cfg, torch.Generator().manual_seed(9), normalize)

    def loss_of_checkpoint() -> float:
        m = SlotMIM(cfg)
        load_checkpoint(run, m, torch.optim.AdamW(param_groups(m, 0.04), lr=0.0))
        with torch.no_grad():
            return float(m(fixed, 0.07, update_center=False)[0])

    before = loss_of_checkpoint()
    main(args + ["--resume"])
    after = loss_of_checkpoint()
    manifest = json.loads((run / "encoder.json").read_text())
    assert manifest["finished"] and manifest["method"] == "slotmim" and manifest["steps"] == 12 * (20 // 8)
    print(f"loss before {before:.4f} after {after:.4f}")
    assert after < before - 0.03, (before, after)
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert all(m["active_slots"] >= 1 for m in metrics if "loss" in m)
    assert Image.open(run / "assign_latest.png").size[0] > 100  # held-out image | prototype map, per row

    # the teacher's encoder, read from the training checkpoint (timm keys under model.encoder.) and the export
    vit = load_vit(str(run / "checkpoint.safetensors"), config="vit_tiny_patch16_64")
    m = SlotMIM(cfg)
    load_checkpoint(run, m, torch.optim.AdamW(param_groups(m, 0.04), lr=0.0))
    theirs, trained = vit.state_dict(), m.encoder.state_dict()
    assert theirs.keys() == trained.keys() and all(torch.equal(theirs[k], trained[k]) for k in theirs)
    frames = bank[:2].numpy()[:, 8:72, 8:72]
    ours = load_encoder(run / "encoder.safetensors", precision="fp32").encode(frames)
    ref = load_encoder(run / "checkpoint.safetensors", config=vit.config, precision="fp32").encode(frames)
    assert np.linalg.norm(ours - ref) < 1e-2 * np.linalg.norm(ref)  # fp16 export vs fp32 weights

    # objectness on held-out simulator frames with their segmentation masks, beside the untrained model
    from learner.vision.objectness import main as objectness

    objectness([str(run), "--tasks", "FrankaPick", "--frames", "3"])
    scored = json.loads((run / "objectness.json").read_text())
    assert scored["frames"] == 3 and scored["objects_per_frame"] >= 1
    for which in ("trained", "untrained"):
        assert 0 < scored[which]["jaccard"] <= 1 and 1 <= scored[which]["active_slots"] <= 16
    assert Image.open(run / "objectness.png").size == (3 * (3 * 64 + 4), 3 * 3 * 66)  # image | objects | prototypes


def test_shipped_slotmim_encoder_loads_by_name_and_differs_from_the_mae():
    manifest = json.loads((PRETRAINED_DIR / "slotmim.json").read_text())
    weights = PRETRAINED_DIR / SHIPPED["slotmim"]
    assert manifest["method"] == "slotmim" and manifest["weights_dtype"] == "fp16"
    assert weights.stat().st_size <= 25 * 2**20
    assert all(t.dtype == torch.float16 for t in load_file(str(weights)).values())
    slotmim = load_encoder("slotmim", precision="fp32")
    assert slotmim.vit.config.to_dict() == manifest["vit_config"]
    frames = np.stack(list(SimFrames("FrankaReach", num_frames=4, image_size=64, seed=5)))
    ours, mae = slotmim.encode(frames), load_encoder("default", precision="fp32").encode(frames)
    assert ours.shape == mae.shape == (4, manifest["vit_config"]["embed_dim"]) and np.isfinite(ours).all()
    assert np.abs(ours - mae).mean() > 0.1 * np.abs(mae).mean()  # a different network, not the MAE again
