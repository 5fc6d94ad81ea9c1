"""Mixed precision under real CPU autocast: the same code `--use_amp` runs on CUDA.

CPU fp16 autocast gives CUDA's dtypes exactly (spconv in fp16, the decoder's convs and heads in fp16, the
losses in fp32); bf16 is the CPU default. Every variant trains a few steps; its autocast loss is compared with
the fp32 loss of the same batch and weights.
"""
import copy
import math
import re

import numpy as np
import pytest
import spconv.pytorch as spconv
import torch
from easydict import EasyDict

from conftest import make_tiny_cfg
from pcdet_bevmae.backends import spconv_cpu
from pcdet_bevmae.checkpoints.files import checkpoint_state, save_checkpoint
from pcdet_bevmae.engine.optimization import build_optimizer
from pcdet_bevmae.engine.trainer import _optimizer_step
from pcdet_bevmae.models.amp import amp_settings, cpu_has_fast_bf16, keep_input_layer_fp32, training_amp
from pcdet_bevmae.models.encoders import VoxelResBackBone8x
from pcdet_bevmae.models.losses import density_loss, masked_chamfer
from test_ablations import tiny_voxel_cfg
from test_losses import brute_chamfer
from test_models import ListDataset, batch_of, build_model, random_scans

spconv_cpu.apply()  # the encoder's first layer also runs alone, outside the encoder's forward

# spconv's fp16 kernels run ~10-100x slower than fp32 on the CPU (numpy's fp16 matmul), their time growing with the
# sites: scans of 5 occupied cells of 10 points (~100 voxels a batch of two).
SCANS = {"k": 5, "per_cell": 10}
# |autocast loss - fp32 loss| / fp32 loss on one batch, same weights. Measured on these scans (5 variants, seeds 3
# and 4): at most 8.5e-4 for fp16 and 6.7e-4 for bf16; the bound is 1 %.
LOSS_RTOL = 0.01
STEPS = 10         # at most; a variant stops after two optimizer steps
VARIANTS = {
    "conv3x3": {"SPARSE": False},
    "conv3x3_sparse": {"SPARSE": True},
    "resblock": {"TYPE": "resblock"},
    "transformer": {"TYPE": "transformer"},
}


def test_input_layer_runs_in_fp32_on_half_features():
    torch.manual_seed(0)
    encoder = VoxelResBackBone8x(EasyDict(), 5, np.array([32, 32, 40]))
    keys = list(encoder.state_dict())
    rng = np.random.default_rng(0)
    sites = np.unique(np.c_[rng.integers(0, 41, 300), rng.integers(0, 32, 300), rng.integers(0, 32, 300)], axis=0)
    coords = torch.from_numpy(np.c_[np.zeros(len(sites)), sites].astype(np.int32))
    feats = torch.randn(len(sites), 5)
    reference = encoder.conv_input(spconv.SparseConvTensor(feats, coords, encoder.sparse_shape, 1)).features

    half = spconv.SparseConvTensor(feats.to(torch.bfloat16), coords, encoder.sparse_shape, 1)
    try:
        encoder.conv_input(half)
        raised = False
    except (RuntimeError, AssertionError, TypeError, ValueError):
        raised = True
    assert raised, "without the wrapper, low-precision features should not pass through the fp32 layer"

    keep_input_layer_fp32(encoder)
    keep_input_layer_fp32(encoder)  # idempotent
    out = encoder.conv_input(half).features
    assert out.dtype == torch.float32
    assert torch.allclose(out, reference, atol=0.05)  # bf16 rounding of the inputs only
    assert list(encoder.state_dict()) == keys


def test_amp_settings_per_device():
    assert amp_settings("cuda") == (torch.float16, True)
    assert amp_settings("cpu") == (torch.bfloat16, False)
    assert amp_settings("cpu", "float16") == (torch.float16, True)
    assert amp_settings("cuda", "bfloat16") == (torch.bfloat16, False)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_losses_run_in_fp32_under_autocast(dtype):
    """Low-precision predictions (what the heads return under autocast) against fp32 targets: the losses take
    them as they are, compute in fp32 and match a float64 brute force of the same (rounded) inputs."""
    gen = torch.Generator().manual_seed(0)
    pred = torch.randn(6, 4, 3, generator=gen).to(dtype).requires_grad_()
    gt_cell = torch.tensor([0, 0, 1, 2, 2, 2, 3, 4, 5, 5])
    gt = torch.randn(len(gt_cell), 3, generator=gen)
    with torch.autocast("cpu", dtype=dtype):
        loss = masked_chamfer(pred, gt, gt_cell)
        dens = density_loss(pred[:, 0, 0], gt[:6, 0])
    assert loss.dtype == dens.dtype == torch.float32
    want = brute_chamfer(pred.detach().double().numpy(), gt.double().numpy(), gt_cell.numpy())
    assert math.isclose(loss.item(), want, rel_tol=1e-5)
    loss.backward()
    assert pred.grad.dtype == dtype and torch.isfinite(pred.grad.float()).all()


def _variant_cfg(variant):
    if variant == "voxel_mae":
        return tiny_voxel_cfg()
    cfg = make_tiny_cfg()
    cfg.MODEL.DECODER.update(VARIANTS[variant])
    return cfg


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=["fp16", "bf16"])
@pytest.mark.parametrize("variant", [*VARIANTS, "voxel_mae"])
def test_training_steps_under_cpu_autocast(variant, dtype, tmp_path, one_thread):
    cfg = _variant_cfg(variant)
    dataset = ListDataset(cfg, random_scans(4, seed=3, **SCANS))
    model = build_model(cfg, dataset)
    keep_input_layer_fp32(model.backbone_3d)
    model.train()
    batches = [batch_of(dataset, [0, 1]), batch_of(dataset, [2, 3])]

    reference = copy.deepcopy(model)
    fp32_loss = reference(dict(batches[0]))[0]["loss"].item()

    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    _, use_scaler = amp_settings("cpu", "float16" if dtype == torch.float16 else "bfloat16")
    scaler = torch.amp.GradScaler("cpu", init_scale=2.0 ** 16) if use_scaler else None
    losses, taken = [], 0
    for step in range(STEPS):
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=dtype):
            ret, tb, _ = model(dict(batches[step % 2]))
        loss = ret["loss"]
        assert loss.dtype == torch.float32 and math.isfinite(loss.item())
        losses.append(loss.item())
        before = [p.detach().clone() for p in model.parameters()]
        scale = scaler.get_scale() if scaler is not None else None
        _optimizer_step(model, optimizer, loss, scaler, cfg.OPTIMIZATION.GRAD_NORM_CLIP)   # the trainer's step
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        assert grads and all(g.dtype == torch.float32 for g in grads)
        if not all(torch.isfinite(g).all() for g in grads):
            # fp16 gradients scaled by 2^16 may overflow at first: the scaler then skips the step and halves the
            # scale, exactly as on CUDA. Without a scaler every gradient must be finite.
            assert scaler is not None and scaler.get_scale() == scale / 2
            assert all(torch.equal(p, q) for p, q in zip(model.parameters(), before))
            continue
        assert not all(torch.equal(p, q) for p, q in zip(model.parameters(), before))
        taken += 1
        if taken == 2:
            break
    assert taken == 2, f"{STEPS} steps, only {taken} with finite gradients"
    assert abs(losses[0] - fp32_loss) <= LOSS_RTOL * fp32_loss, (losses[0], fp32_loss)
    assert all(p.dtype == torch.float32 for p in model.parameters())
    moved = [n for (n, p), q in zip(model.named_parameters(), reference.parameters()) if not torch.equal(p, q)]
    assert len(moved) > 0.9 * len(list(model.parameters()))

    path = tmp_path / "ckpt.pth"
    save_checkpoint(checkpoint_state(model, optimizer, 1, len(losses)), path)
    state = torch.load(path, weights_only=True)
    for key, value in model.state_dict().items():
        assert torch.equal(state["model_state"][key], value)
        if value.is_floating_point():
            assert state["model_state"][key].dtype == torch.float32


def test_sparse_decoder_equals_dense_under_autocast(one_thread):
    """The support conv runs its GEMMs in the autocast dtype as nn.Conv2d does, its BatchNorm in fp32: under
    fp16 autocast the SPARSE loss stays within fp16 rounding of the dense one."""
    cfg = make_tiny_cfg()
    cfg.MODEL.DECODER.SPARSE = False
    dataset = ListDataset(cfg, random_scans(2, seed=4, **SCANS))
    dense = build_model(cfg, dataset)
    cfg_sparse = make_tiny_cfg()
    cfg_sparse.MODEL.DECODER.SPARSE = True
    sparse = build_model(cfg_sparse, dataset)
    sparse.load_state_dict(dense.state_dict())
    batch = batch_of(dataset, [0, 1])
    out = {}
    for name, model in (("dense", dense), ("sparse", sparse)):
        keep_input_layer_fp32(model.backbone_3d)
        model.train()
        with torch.autocast("cpu", dtype=torch.float16):
            out[name] = model(dict(batch))[0]["loss"].item()
    assert math.isclose(out["dense"], out["sparse"], rel_tol=5e-3), out


def test_use_amp_falls_back_to_fp32_on_a_cpu_without_fast_bf16():
    assert training_amp("cpu", "auto", fast_bf16=True) == (torch.bfloat16, False, None)
    dtype, scaler, note = training_amp("cpu", "auto", fast_bf16=False)
    assert dtype is None and not scaler and "training in fp32" in note and "AMP_DTYPE bfloat16" in note
    dtype, _, note = training_amp("cpu", "bfloat16", fast_bf16=False)  # asked for by name: kept, with a warning
    assert dtype == torch.bfloat16 and "emulated" in note
    assert training_amp("cpu", "float16", fast_bf16=False) == (torch.float16, True, None)
    assert training_amp("cuda", "auto", fast_bf16=False) == (torch.float16, True, None)


FAST_BF16 = cpu_has_fast_bf16()
AUTO_ON_THIS_CPU = "bfloat16 autocast;" if FAST_BF16 else None


@pytest.mark.parametrize("amp_dtype,expect", [("auto", AUTO_ON_THIS_CPU), ("bfloat16", "bfloat16 autocast;"),
                                              ("float16", "float16 autocast with a GradScaler")])
def test_train_py_use_amp_on_cpu(amp_dtype, expect, tmp_path, demo_scans):
    """`tools/train.py --use_amp` end to end on generated scans: CPU bf16 by default where the CPU has fast bf16,
    fp32 with one log line where it has not; bf16 or fp16 + GradScaler (CUDA's path) on request."""
    from test_faults import folder_args, train

    out = tmp_path / "run"
    scans = demo_scans(4, num_beams=2, azimuth_steps=64)   # small scans: fp16 is slow on the CPU (see SCANS)
    log = train(folder_args(out, scans, "--use_amp", sets=["OPTIMIZATION.AMP_DTYPE", amp_dtype]))
    if expect is None:
        assert log.count("--use_amp: training in fp32: this CPU") == 1 and "AMP on cpu" not in log
    else:
        assert f"AMP on cpu: {expect}" in log
    losses = re.search(r"epoch 1/1: mean loss ([0-9.]+) over (\d+) iterations", log)
    assert losses and math.isfinite(float(losses.group(1))) and int(losses.group(2)) == 2
    state = torch.load(out / "ckpt" / "checkpoint_epoch_1.pth", weights_only=True)
    assert all(v.dtype in (torch.float32, torch.int64) for v in state["model_state"].values())


@pytest.mark.parametrize("key,value", [("AMP_DTYPE", "half"), ("USE_AMP", "yes"), ("LOSS_SCALE_FP16", 0)])
def test_amp_config_values_are_checked(key, value):
    from pcdet_bevmae.config import ConfigError
    from pcdet_bevmae.schema import validate_config

    cfg = make_tiny_cfg()
    cfg.OPTIMIZATION[key] = value
    with pytest.raises(ConfigError, match=f"OPTIMIZATION.{key}"):
        validate_config(cfg)
