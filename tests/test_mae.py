"""MAE: masking, loss on masked patches only, patchify, and the pre-training command's checkpoints and resume."""

import json

import numpy as np
import pytest
import torch
from image_folders import write_gradient_images
from PIL import Image

from learner.vision.encoder import load_encoder
from learner.vision.mae import MAEConfig, MaskedAutoencoderViT
from learner.vision.pretrain import PretrainConfig, lr_at, main, random_resized_crop

# The smallest named encoder keeps these fast: 16 patches of a 64 px image.
CFG = MAEConfig(encoder="vit_tiny_patch16_64", decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2)
TINY_ARGS = ["--encoder", CFG.encoder, "--decoder-embed-dim", "32", "--decoder-depth", "1", "--decoder-num-heads", "2"]
"""The pre-training command's flags for CFG."""


@pytest.fixture(scope="module")
def mae():
    torch.manual_seed(0)
    return MaskedAutoencoderViT(CFG)


def test_random_masking_ratio_per_sample_and_restore(mae):
    x = torch.arange(8 * 16, dtype=torch.float32).reshape(8, 16, 1).expand(8, 16, 4).contiguous()
    kept, mask, ids_restore = mae.random_masking(x, 0.75, torch.Generator().manual_seed(0))
    assert kept.shape == (8, 4, 4)
    assert torch.equal(mask.sum(1), torch.full((8,), 12.0))
    assert len({tuple(m.tolist()) for m in mask}) > 1  # each image draws its own mask
    for i in range(8):
        # the kept tokens are exactly the unmasked positions
        positions = (kept[i, :, 0] - 16 * i).long()
        assert set(positions.tolist()) == set(torch.nonzero(mask[i] == 0).flatten().tolist())
        # ids_restore undoes the shuffle: [kept, removed] gathered with it is the original order
        removed = torch.nonzero(mask[i] == 1).flatten()
        shuffled = torch.cat([positions, removed[torch.randperm(len(removed))]])
        assert torch.equal(shuffled[ids_restore[i]][mask[i] == 0], torch.nonzero(mask[i] == 0).flatten())


def test_encoder_sees_only_visible_patches(mae):
    imgs = torch.randn(2, 3, 64, 64)
    latent, mask, _ = mae.forward_encoder(imgs, 0.75, torch.Generator().manual_seed(3))
    assert latent.shape == (2, 1 + 4, 192)
    # changing a removed patch's pixels leaves the latent unchanged; changing a visible one does not
    p = 16
    removed, visible = int(torch.nonzero(mask[0] == 1)[0]), int(torch.nonzero(mask[0] == 0)[0])
    for idx, should_change in ((removed, False), (visible, True)):
        edited = imgs.clone()
        r, c = divmod(idx, 4)
        edited[0, :, r * p : (r + 1) * p, c * p : (c + 1) * p] += 1.0
        latent2, _, _ = mae.forward_encoder(edited, 0.75, torch.Generator().manual_seed(3))
        assert torch.allclose(latent, latent2) != should_change


def test_loss_counts_masked_patches_only(mae):
    imgs = torch.randn(3, 3, 64, 64)
    _, pred, mask = mae(imgs, generator=torch.Generator().manual_seed(1))
    loss = mae.forward_loss(imgs, pred, mask)
    changed = pred.detach().clone()
    changed[mask == 0] += 5.0  # visible patches' predictions
    assert torch.allclose(mae.forward_loss(imgs, changed, mask), loss)
    changed[mask == 1] += 5.0
    assert mae.forward_loss(imgs, changed, mask) > loss + 1.0
    # norm_pix_loss: a perfect prediction of the per-patch normalised target gives zero loss
    target = mae.patchify(imgs)
    target = (target - target.mean(-1, keepdim=True)) / (target.var(-1, keepdim=True) + 1e-6) ** 0.5
    assert float(mae.forward_loss(imgs, target, mask)) < 1e-8


def test_patchify_round_trip(mae):
    imgs = torch.randn(2, 3, 64, 64)
    patches = mae.patchify(imgs)
    assert patches.shape == (2, 16, 16 * 16 * 3)
    assert torch.equal(patches[0, 1], imgs[0, :, 0:16, 16:32].permute(1, 2, 0).reshape(-1))  # row-major, (p, q, c)
    assert torch.equal(mae.unpatchify(patches), imgs)


def test_schedule_and_crops():
    cfg = PretrainConfig(epochs=10, warmup_epochs=2, base_lr=1.5e-4, batch_size=512)
    peak = 1.5e-4 * 2
    assert lr_at(cfg, 0) == 0 and lr_at(cfg, 1) == pytest.approx(peak / 2)
    assert lr_at(cfg, 2) == pytest.approx(peak) and lr_at(cfg, 6) == pytest.approx(peak / 2)
    assert lr_at(cfg, 10) == pytest.approx(0)
    x = torch.rand(16, 3, 96, 96)
    crops = random_resized_crop(x, 64, 0.2, torch.Generator().manual_seed(0))
    assert crops.shape == (16, 3, 64, 64)
    assert crops.min() >= 0 and crops.max() <= 1
    # whole-image crops of a constant image stay constant
    assert torch.allclose(
        random_resized_crop(torch.full((2, 3, 96, 96), 0.3), 64, 1.0, torch.Generator().manual_seed(0)),
        torch.tensor(0.3),
    )


def test_pretrain_checkpoints_resume_and_export(tmp_path):
    write_gradient_images(tmp_path / "data", 24)
    args = [*TINY_ARGS, "--data", str(tmp_path / "data"), "--out", str(tmp_path / "run"), "--epochs", "3.4"]
    args += ["--batch-size", "8", "--holdout", "4", "--checkpoint-every", "5", "--bank-size", "72"]
    main(args + ["--max-minutes", "1e-9"])  # stops at once, after one checkpoint
    run = tmp_path / "run"
    assert json.loads((run / "checkpoint.json").read_text())["step"] == 0
    with pytest.raises(FileExistsError, match="--resume"):
        main(args)
    main(args + ["--resume"])
    meta = json.loads((run / "checkpoint.json").read_text())
    assert meta["step"] == 17  # 3.4 epochs of 44 // 8 steps: a fraction of an epoch (equal budgets on other data)
    manifest = json.loads((run / "encoder.json").read_text())
    assert manifest["finished"] and manifest["data"]["images_per_source"] == {"a": 24, "b": 24}
    assert manifest["vit_config"]["patch_size"] == 16 and manifest["steps"] == meta["step"]
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics if "loss" in m] == list(range(1, meta["step"] + 1))
    for png in ("loss_curve.png", "recon_latest.png"):
        assert Image.open(run / png).size[0] > 100

    # the exported encoder is the trained one, and the full checkpoint holds the same weights
    enc = load_encoder(run / "encoder.safetensors", precision="fp32")
    mae = MaskedAutoencoderViT(MAEConfig(**manifest["mae_config"]))
    from learner.vision.pretrain import load_checkpoint, param_groups

    opt = torch.optim.AdamW(param_groups(mae, 0.05), lr=0.0)
    load_checkpoint(run, mae, opt)
    assert len(opt.state) == len([p for p in mae.parameters() if p.requires_grad])
    images = np.random.default_rng(1).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    ref = load_encoder(run / "checkpoint.safetensors", config=enc.config, precision="fp32").encode(images)
    ours = enc.encode(images)
    assert np.linalg.norm(ours - ref) < 1e-2 * np.linalg.norm(ref)  # fp16 export vs fp32 weights


def test_time_budget_ends_the_schedule(tmp_path):
    write_gradient_images(tmp_path / "data", 12)
    args = [*TINY_ARGS, "--data", str(tmp_path / "data"), "--out", str(tmp_path / "run"), "--epochs", "50"]
    main(args + ["--batch-size", "4", "--holdout", "2", "--time-budget-minutes", "1e-4", "--bank-size", "64"])
    manifest = json.loads((tmp_path / "run" / "encoder.json").read_text())
    assert manifest["finished"] and 1 <= manifest["steps"] < manifest["total_steps"] == 50 * (22 // 4)
