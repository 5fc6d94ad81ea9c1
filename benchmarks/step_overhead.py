"""What BEV-MAE costs on top of the encoder it trains.

    python benchmarks/step_overhead.py [--cfg_file CFG] [--points DIR] [--batch_size 2] [--steps 7] [--threads 2]
        [--memory_steps 3] [--device cpu|cuda] [--set KEY VALUE ...]

In one process, after warm-up, in pairs on the same batch (the order alternating from pair to pair):
- step: a whole pre-training step on already voxelized frames: masking and targets, token VFE, encoder,
  HeightCompression (not built by the sparse decoder), decoder, loss, backward, optimizer step;
- encoder: the same encoder's forward + backward on the same voxels (MeanVFE features, nothing masked).
Median, min and max of the wall time of each; then, in separate calls, the median peak memory of each: on CUDA
the growth of max allocated; on CPU its twin, the peak of the tensors the call creates (exact, repeatable), and
the process's RSS growth (which also holds what the heap allocator keeps, and varies from run to run).
DIR holds `.npy` / `.bin` frames (x, y, z, intensity, elongation); without it, Waymo-sized frames are generated.
The last line is `overhead_ratio=X paired_ratio=P peak_mem_ratio=Y [rss_ratio=R] step_s=A encoder_s=B`: X, Y and
R ratios of the medians (Y of tensor / allocated memory, R of RSS growth, CPU only), P the median of the pairs'
step / encoder.
"""
import argparse
import copy
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_common import (Meter, add_threads_arg, load_warning, pin_threads, run_processor_steps, spread,  # noqa: E402
                          step_names, tensor_peak)
from scan_frames import frames_dir  # noqa: E402
from pcdet_bevmae.datasets import build_dataset, collate_batch  # noqa: E402
from pcdet_bevmae.engine.optimization import build_optimizer  # noqa: E402
from pcdet_bevmae.engine.trainer import load_data_to_device  # noqa: E402
from pcdet_bevmae.models import build_network  # noqa: E402
from pcdet_bevmae.processor.bev_masking import MASK_OUTPUT_KEYS  # noqa: E402
from pcdet_bevmae.processor.sample_rng import RNG_KEY, make_rng_key  # noqa: E402
from pcdet_bevmae.defaults import MASKING_STEPS  # noqa: E402
from pcdet_bevmae.schema import load_config, validate_config  # noqa: E402


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cfg_file", default="cfgs/waymo/bevmae_pretrain.yaml")
    parser.add_argument("--points", default=None)
    parser.add_argument("--batch_size", type=int, default=2)
    parser.add_argument("--steps", type=int, default=7, help="timed pairs (at least 5 for min / median / max)")
    parser.add_argument("--memory_steps", type=int, default=3, help="calls of each measured for peak memory")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    add_threads_arg(parser)
    parser.add_argument("--set", dest="set_cfgs", nargs=argparse.REMAINDER, default=None)
    return parser.parse_args()


def voxelized_frames(dataset, count):
    """Samples processed up to (not including) the masking step, plus a function running that step later."""
    processor = dataset.data_processor
    mask_name = next(name for name in step_names(processor) if name in MASKING_STEPS.values())

    def mask_step(data_dict):
        return run_processor_steps(processor, data_dict, start=mask_name)
    frames = []
    for index in range(count):
        data = dataset.get_sample(index % len(dataset))
        data[RNG_KEY] = make_rng_key(0, 0, index)
        data = dataset.data_augmentor.forward(data)
        data = dataset.point_feature_encoder.forward(data)
        data = run_processor_steps(processor, data, stop_before=mask_name)
        frames.append(data)
    return frames, mask_step


def main():
    args = parse_args()
    threads = pin_threads(args.threads)
    device = torch.device(args.device)
    cfg = load_config(args.cfg_file, args.set_cfgs, validate=False)
    points = frames_dir(args.points, args.batch_size * 2)
    cfg.DATA_CONFIG.DATASET = "FolderDataset"
    cfg.DATA_CONFIG.DATA_PATH = points
    validate_config(cfg)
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
    fns = {"step": full_step, "encoder": encoder_only}
    for i in range(args.warmup):
        for fn in fns.values():
            fn(batches[i % len(batches)])
    # Time and memory in separate calls (see Meter.time); each timed pair runs both on the same batch, in an
    # order that alternates, so drift and the cache one leaves for the other fall on both alike.
    times = {name: [] for name in fns}
    for i in range(args.steps):
        samples = batches[i % len(batches)]
        for name in (("step", "encoder") if i % 2 == 0 else ("encoder", "step")):
            times[name].append(meter.time(lambda: fns[name](samples)))
    memory = {name: [] for name in fns}
    rss = {name: [] for name in fns}
    for i in range(args.memory_steps):
        samples = batches[i % len(batches)]
        for name in (("step", "encoder") if i % 2 == 0 else ("encoder", "step")):
            if device.type == "cpu":
                memory[name].append(tensor_peak(lambda: fns[name](samples)))
                rss[name].append(meter(lambda: fns[name](samples))[1])
            else:
                memory[name].append(meter(lambda: fns[name](samples))[1])

    voxels = np.median([len(f["voxels"]) for f in frames])
    decoder = model.bevmae_decoder
    form = "sparse" if getattr(decoder, "reads_encoded_tensor", lambda d: False)(device) else "dense"
    print(f"config {args.cfg_file}; decoder {cfg.MODEL.DECODER.get('TYPE')} ({form}); device {device}; batch "
          f"{args.batch_size}; {args.steps} timed steps after {args.warmup} warm-up; median {voxels:.0f} voxels "
          f"per frame; torch threads {threads}")
    warning = load_warning()
    if warning:
        print(warning)
    cpu = device.type == "cpu"
    print("| measured | median s | min s | max s | peak tensor memory MB | peak RSS growth MB |" if cpu else
          "| measured | median s | min s | max s | peak allocated MB |")
    print("|---|---|---|---|---|---|" if cpu else "|---|---|---|---|---|")
    med = {}
    for name in fns:
        seconds = spread(times[name])
        med[name] = (seconds[0], spread(memory[name])[0], spread(rss[name])[0])
        row = f"| {name} | {seconds[0]:.3f} | {seconds[1]:.3f} | {seconds[2]:.3f} | {med[name][1] / 2**20:.0f} |"
        print(row + (f" {med[name][2] / 2**20:.0f} |" if cpu else ""))
    overhead = med["step"][0] / med["encoder"][0]
    paired = spread([s / e for s, e in zip(times["step"], times["encoder"])])
    mem_ratio = med["step"][1] / max(med["encoder"][1], 1)
    rss_ratio = f" rss_ratio={med['step'][2] / max(med['encoder'][2], 1):.3f}" if cpu else ""
    print(f"step / encoder of each timed pair: median {paired[0]:.3f}, min {paired[1]:.3f}, max {paired[2]:.3f}")
    print(f"overhead_ratio={overhead:.3f} paired_ratio={paired[0]:.3f} peak_mem_ratio={mem_ratio:.3f}{rss_ratio} "
          f"step_s={med['step'][0]:.4f} encoder_s={med['encoder'][0]:.4f}")

if __name__ == "__main__":
    main()
