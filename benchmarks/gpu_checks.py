"""Acceptance checks of the paths only a GPU takes, on Waymo-sized frames; one table, exit 1 on any failure.

    python benchmarks/gpu_checks.py [--cfg_file CFG] [--points DIR] [--batch_size 2] [--device cuda|cpu]

- amp_loss: the same batch and weights under fp32 and under `--use_amp`'s autocast (fp16 on CUDA, bf16 on CPU):
  relative loss difference at most 1 %.
- amp_steps: a few optimizer steps under autocast (with a GradScaler for fp16): finite losses, fp32 weights,
  at least one step taken.
- sparse_vs_dense: DECODER.SPARSE against the dense 3x3 decoder, same weights and batch, fp32: equal loss and
  gradients (relative 1e-4 each, the gradients as one vector).
- time and peak memory of one fp32 and one AMP step (CUDA: max allocated).
`--device cpu` rehearses the same script where no GPU is lent (with small frames it runs in a minute).
"""
import argparse
import copy
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from scan_frames import frames_dir  # noqa: E402
from bench_common import Meter  # noqa: E402
from step_overhead import voxelized_frames  # noqa: E402
from pcdet_bevmae.datasets import build_dataset, collate_batch  # noqa: E402
from pcdet_bevmae.engine.optimization import build_optimizer  # noqa: E402
from pcdet_bevmae.engine.trainer import load_data_to_device  # noqa: E402
from pcdet_bevmae.models import build_network  # noqa: E402
from pcdet_bevmae.models.amp import amp_settings, keep_input_layer_fp32  # noqa: E402
from pcdet_bevmae.schema import load_config, validate_config  # noqa: E402

AMP_RTOL = 0.01


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cfg_file", default="cfgs/waymo/bevmae_pretrain.yaml")
    parser.add_argument("--points", default=None, help="folder of scans; default: generated Waymo-sized frames")
    parser.add_argument("--batch_size", type=int, default=2)
    parser.add_argument("--amp_steps", type=int, default=4)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--set", dest="set_cfgs", nargs=argparse.REMAINDER, default=None)
    return parser.parse_args()


def build(cfg_file, points, set_cfgs, device, sparse=False):
    cfg = load_config(cfg_file, set_cfgs, validate=False)
    cfg.DATA_CONFIG.DATASET, cfg.DATA_CONFIG.DATA_PATH = "FolderDataset", points
    cfg.MODEL.DECODER.SPARSE = sparse
    validate_config(cfg)
    dataset = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    torch.manual_seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset).to(device).train()
    return cfg, dataset, model


def batch_of(frames, mask_step, device):
    return load_data_to_device(collate_batch([mask_step(data_dict=copy.copy(f)) for f in frames]), device)


def rel(a, b):
    return abs(a - b) / max(abs(b), 1e-12)


def main():
    args = parse_args()
    device = torch.device(args.device)
    points = frames_dir(args.points, args.batch_size)
    cfg, dataset, model = build(args.cfg_file, points, args.set_cfgs, device)
    frames, mask_step = voxelized_frames(dataset, args.batch_size)
    batch = batch_of(frames, mask_step, device)
    amp_dtype, use_scaler = amp_settings(device.type)
    meter = Meter(device)
    rows, failed = [], False

    def record(name, ok, figure):
        nonlocal failed
        failed |= not ok
        rows.append((name, "ok" if ok else "FAIL", figure))

    # fp32 and AMP losses of the same batch and weights
    reference = copy.deepcopy(model)
    fp32_loss = reference(dict(batch))[0]["loss"].item()
    keep_input_layer_fp32(model.backbone_3d)
    with torch.autocast(device.type, dtype=amp_dtype):
        amp_loss = copy.deepcopy(model)(dict(batch))[0]["loss"].item()
    record("amp_loss", math.isfinite(amp_loss) and rel(amp_loss, fp32_loss) <= AMP_RTOL,
           f"fp32 {fp32_loss:.5f}, {str(amp_dtype)[6:]} {amp_loss:.5f}, relative {rel(amp_loss, fp32_loss):.2e}")

    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    scaler = torch.amp.GradScaler(device.type, init_scale=cfg.OPTIMIZATION.LOSS_SCALE_FP16) if use_scaler else None
    losses, taken = [], 0

    def amp_step():
        nonlocal taken
        optimizer.zero_grad(set_to_none=True)
        with torch.autocast(device.type, dtype=amp_dtype):
            loss = model(dict(batch))[0]["loss"]
        losses.append(loss.item())
        if scaler is None:
            loss.backward()
            optimizer.step()
            taken += 1
            return
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
        scale = scaler.get_scale()
        scaler.step(optimizer)
        scaler.update()
        taken += scaler.get_scale() >= scale

    amp_time, amp_mem = min(meter(amp_step) for _ in range(args.amp_steps))
    weights_fp32 = all(p.dtype == torch.float32 for p in model.parameters())
    record("amp_steps", all(map(math.isfinite, losses)) and weights_fp32 and taken > 0,
           f"{args.amp_steps} steps, {taken} taken, losses {', '.join(f'{v:.4f}' for v in losses)}")

    ref_optimizer = build_optimizer(reference, cfg.OPTIMIZATION)

    def fp32_step():
        ref_optimizer.zero_grad(set_to_none=True)
        reference(dict(batch))[0]["loss"].backward()
        ref_optimizer.step()

    fp32_time, fp32_mem = min(meter(fp32_step) for _ in range(2))
    record("step_time", True, f"fp32 {fp32_time:.3f} s / {fp32_mem / 2**20:.0f} MB, AMP {amp_time:.3f} s / "
           f"{amp_mem / 2**20:.0f} MB (best of the timed steps)")

    # dense vs SPARSE decoder, fp32
    _, _, dense = build(args.cfg_file, points, args.set_cfgs, device)
    _, _, sparse = build(args.cfg_file, points, args.set_cfgs, device, sparse=True)
    sparse.load_state_dict(dense.state_dict())
    out = {}
    for name, net in (("dense", dense), ("sparse", sparse)):
        loss = net(dict(batch))[0]["loss"]
        loss.backward()
        out[name] = (loss.item(), {n: p.grad.detach().clone() for n, p in net.named_parameters()
                                   if p.grad is not None})
    # over all gradients together: the biases before BatchNorms have a true gradient of 0 and differ in rounding
    dense_grad = torch.cat([g.flatten() for g in out["dense"][1].values()])
    sparse_grad = torch.cat([out["sparse"][1][n].flatten() for n in out["dense"][1]])
    grad_err = ((sparse_grad - dense_grad).norm() / dense_grad.norm()).item()
    same_keys = out["dense"][1].keys() == out["sparse"][1].keys()
    record("sparse_vs_dense", same_keys and rel(out["sparse"][0], out["dense"][0]) <= 1e-4 and grad_err <= 1e-4,
           f"loss {out['dense'][0]:.6f} vs {out['sparse'][0]:.6f}, gradients |sparse - dense| / |dense| "
           f"{grad_err:.2e}")

    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    voxels = sum(len(f["voxels"]) for f in frames) / len(frames)
    print(f"device {name}; config {args.cfg_file}; batch {args.batch_size}; {voxels:.0f} voxels per frame; "
          f"torch threads {torch.get_num_threads()}")
    print("| check | result | figure |")
    print("|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print("gpu_checks=" + ("FAIL" if failed else "ok"))
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
