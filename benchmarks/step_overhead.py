"""What BEV-MAE costs on top of the encoder it trains.

    python benchmarks/step_overhead.py --cfg_file CFG --points DIR --batch_size B --steps S [--device cpu|cuda]

In one process, alternating, after warm-up:
- step: a whole pre-training step on already voxelized frames: masking and targets, token VFE, encoder,
  HeightCompression, decoder, loss, backward, optimizer step;
- encoder: the same encoder's forward + backward on the same voxels (MeanVFE features, nothing masked).
Medians of the wall time, and the peak memory of each (RSS growth on CPU, max allocated on CUDA).
DIR holds `.npy` / `.bin` frames (x, y, z, intensity, elongation); without it, Waymo-sized frames are generated.
The last line is `overhead_ratio=X peak_mem_ratio=Y step_s=A encoder_s=B`.
"""
import argparse
import copy
import ctypes
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scan_frames import frames_dir  # noqa: E402
from pcdet_bevmae.config import cfg_from_yaml_file  # noqa: E402
from pcdet_bevmae.datasets import build_dataset, collate_batch  # noqa: E402
from pcdet_bevmae.engine.optimization import build_optimizer  # noqa: E402
from pcdet_bevmae.engine.trainer import load_data_to_device  # noqa: E402
from pcdet_bevmae.models import build_network  # noqa: E402
from pcdet_bevmae.processor.bev_masking import MASK_OUTPUT_KEYS  # noqa: E402
from pcdet_bevmae.processor.sample_rng import RNG_KEY, make_rng_key  # noqa: E402
from pcdet_bevmae.schema import MASKING_STEPS  # noqa: E402


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cfg_file", default="cfgs/waymo/bevmae_pretrain.yaml")
    parser.add_argument("--points", default=None)
    parser.add_argument("--batch_size", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--set", dest="set_cfgs", nargs=argparse.REMAINDER, default=None)
    return parser.parse_args()


def proc_status_bytes(field):
    """A memory figure of this process from /proc/self/status: VmRSS (now) or VmHWM (peak)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    return 0


def reset_peak_rss():
    """Hand freed heap memory back to the OS, then restart the peak counter, so each call's growth counts."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


class Meter:
    """Wall time and peak memory growth of one call."""

    def __init__(self, device):
        self.device = device

    def __call__(self, fn):
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
        else:
            reset_peak_rss()
            base = proc_status_bytes("VmRSS")
        start = time.perf_counter()
        fn()
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            peak = torch.cuda.max_memory_allocated() - base
        else:
            peak = proc_status_bytes("VmHWM") - base
        return time.perf_counter() - start, peak


def voxelized_frames(dataset, count):
    """Samples processed up to (not including) the masking step, plus that step to run later."""
    queue = dataset.data_processor.data_processor_queue
    mask_step = queue[-1]
    assert mask_step.keywords["config"].NAME in MASKING_STEPS.values(), "the masking step must be the last step"
    frames = []
    for index in range(count):
        data = dataset.get_sample(index % len(dataset))
        data[RNG_KEY] = make_rng_key(0, 0, index)
        data = dataset.data_augmentor.forward(data)
        data = dataset.point_feature_encoder.forward(data)
        for step in queue[:-1]:
            data = step(data_dict=data)
        frames.append(data)
    return frames, mask_step


def main():
    args = parse_args()
    device = torch.device(args.device)
    cfg = cfg_from_yaml_file(args.cfg_file)
    if args.set_cfgs:
        from pcdet_bevmae.config import cfg_from_list
        cfg_from_list(args.set_cfgs, cfg)
    points = frames_dir(args.points, args.batch_size * 2)
    cfg.DATA_CONFIG.DATASET = "FolderDataset"
    cfg.DATA_CONFIG.DATA_PATH = points
    dataset = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset).to(device).train()
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    frames, mask_step = voxelized_frames(dataset, args.batch_size * 2)
    batches = [frames[i:i + args.batch_size] for i in range(0, len(frames), args.batch_size)]

    def full_step(samples):
        masked = [mask_step(data_dict=copy.copy(s)) for s in samples]
        batch = load_data_to_device(collate_batch(masked), device)
        optimizer.zero_grad(set_to_none=True)
        ret, _, _ = model(batch)
        ret["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.OPTIMIZATION.GRAD_NORM_CLIP)
        optimizer.step()

    def encoder_only(samples):
        plain = [{k: v for k, v in s.items() if k not in MASK_OUTPUT_KEYS} for s in samples]
        batch = load_data_to_device(collate_batch(plain), device)
        model.zero_grad(set_to_none=True)
        batch = model.vfe(batch)
        batch = model.backbone_3d(batch)
        batch["encoded_spconv_tensor"].features.sum().backward()

    meter = Meter(device)
    results = {"step": [], "encoder": []}
    for i in range(args.warmup + args.steps):
        samples = batches[i % len(batches)]
        for name, fn in (("step", full_step), ("encoder", encoder_only)):
            seconds, peak = meter(lambda: fn(samples))
            if i >= args.warmup:
                results[name].append((seconds, peak))

    med = {name: (float(np.median([r[0] for r in rows])), float(np.median([r[1] for r in rows])))
           for name, rows in results.items()}
    voxels = np.median([len(f["voxels"]) for f in frames])
    print(f"config {args.cfg_file}; device {device}; batch {args.batch_size}; {args.steps} timed steps after "
          f"{args.warmup} warm-up; median {voxels:.0f} voxels per frame; torch threads {torch.get_num_threads()}")
    print("| measured | median s | peak memory MB |")
    print("|---|---|---|")
    for name, (seconds, peak) in med.items():
        print(f"| {name} | {seconds:.3f} | {peak / 2**20:.0f} |")
    overhead = med["step"][0] / med["encoder"][0]
    mem_ratio = med["step"][1] / max(med["encoder"][1], 1)
    print(f"overhead_ratio={overhead:.3f} peak_mem_ratio={mem_ratio:.3f} step_s={med['step'][0]:.4f} "
          f"encoder_s={med['encoder'][0]:.4f}")


if __name__ == "__main__":
    main()
