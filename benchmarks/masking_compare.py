"""What the masking strategy and the decoder cost: the paper's masking-strategy and decoder tables, as ratios.

    python benchmarks/masking_compare.py [--points DIR] [--batch_size B] [--steps 5] [--threads 2]
                                         [--device cpu|cuda] [--variants bev,resblock,transformer,voxel,bev_sparse]

In one process, alternating between the variants step by step, after warm-up: a whole pre-training step
(masking and targets, VFE, encoder, decoder, loss, backward, optimizer step) of each ablation config on the
same voxelized frames, and the encoder alone (forward + backward on all voxels, as in step_overhead.py).
Medians (and min-max) of the wall time and medians of the peak memory of each call (RSS growth on CPU, max
allocated on CUDA), reported against BEV masking with the dense conv3x3 decoder. The paper (8 GPUs): BEV 1x / 4.1 GB vs voxel
1.4x / 12.6 GB; decoders conv3x3 1x, resblock 1.2x, transformer 1.4x.
DIR holds `.npy` / `.bin` frames (x, y, z, intensity, elongation); without it, Waymo-sized frames are generated.
The last line is `voxel_time_ratio=.. voxel_mem_ratio=.. resblock_time_ratio=.. transformer_time_ratio=..`.
"""
import argparse
import copy
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_common import Meter, add_threads_arg, load_warning, pin_threads, spread  # noqa: E402
from step_overhead import voxelized_frames  # noqa: E402

from scan_frames import frames_dir  # noqa: E402
from pcdet_bevmae.datasets import build_dataset, collate_batch  # noqa: E402
from pcdet_bevmae.engine.optimization import build_optimizer  # noqa: E402
from pcdet_bevmae.engine.trainer import load_data_to_device  # noqa: E402
from pcdet_bevmae.models import build_network  # noqa: E402
from pcdet_bevmae.schema import load_config, validate_config  # noqa: E402

ABLATIONS = HERE.parent / "cfgs" / "waymo" / "ablations"
# name: (label, config, MODEL.DECODER overrides, paper time, paper memory)
VARIANTS = {
    "bev": ("BEV masking, conv3x3 decoder (dense)", "masking_bev.yaml", {"SPARSE": False}, "1x", "4.1 GB"),
    "resblock": ("BEV masking, resblock decoder", "decoder_resblock.yaml", {}, "1.2x", "-"),
    "transformer": ("BEV masking, transformer decoder", "decoder_transformer.yaml", {}, "1.4x", "-"),
    "voxel": ("voxel masking, sparse inverse-conv decoder", "masking_voxel.yaml", {}, "1.4x", "12.6 GB"),
    "bev_sparse": ("BEV masking, conv3x3 on its support", "masking_bev.yaml", {"SPARSE": True}, "-", "-"),
}


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", default=None)
    parser.add_argument("--batch_size", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--variants", default="bev,resblock,transformer,voxel")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    add_threads_arg(parser)
    return parser.parse_args()


def load_cfg(name, decoder_overrides):
    cfg = load_config(ABLATIONS / name, validate=False)
    cfg.MODEL.DECODER.update(decoder_overrides)
    return validate_config(cfg)


class Variant:
    def __init__(self, key, points, batch_size, device):
        self.key = key
        self.label, cfg_name, overrides, self.paper_time, self.paper_mem = VARIANTS[key]
        extra = ", ".join(f"DECODER.{k}: {v}" for k, v in overrides.items())
        self.cfg_name = cfg_name + (f" + {extra}" if extra else "")
        cfg = load_cfg(cfg_name, overrides)
        cfg.DATA_CONFIG.DATASET = "FolderDataset"
        cfg.DATA_CONFIG.DATA_PATH = points
        self.cfg = cfg
        self.device = device
        dataset = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
        torch.manual_seed(0)
        self.model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset).to(device).train()
        self.optimizer = build_optimizer(self.model, cfg.OPTIMIZATION)
        frames, self.mask_step = voxelized_frames(dataset, batch_size * 2)
        self.frames = frames
        self.batches = [frames[i:i + batch_size] for i in range(0, len(frames), batch_size)]
        self.num_params = sum(p.numel() for p in self.model.parameters())

    def step(self, i):
        samples = self.batches[i % len(self.batches)]
        masked = [self.mask_step(data_dict=copy.copy(s)) for s in samples]
        batch = load_data_to_device(collate_batch(masked), self.device)
        self.optimizer.zero_grad(set_to_none=True)
        ret, _, _ = self.model(batch)
        ret["loss"].backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.OPTIMIZATION.GRAD_NORM_CLIP)
        self.optimizer.step()

    def encoder_only(self, i):
        from pcdet_bevmae.processor.bev_masking import MASK_OUTPUT_KEYS

        samples = self.batches[i % len(self.batches)]
        plain = [{k: v for k, v in s.items() if k not in MASK_OUTPUT_KEYS} for s in samples]
        batch = load_data_to_device(collate_batch(plain), self.device)
        self.model.zero_grad(set_to_none=True)
        batch = self.model.vfe(batch)
        batch = self.model.backbone_3d(batch)
        batch["encoded_spconv_tensor"].features.sum().backward()


def main():
    args = parse_args()
    threads = pin_threads(args.threads)
    device = torch.device(args.device)
    keys = [k.strip() for k in args.variants.split(",") if k.strip()]
    unknown = sorted(set(keys) - set(VARIANTS))
    if unknown:
        raise SystemExit(f"--variants: unknown {unknown}; known {sorted(VARIANTS)}")
    if "bev" not in keys:
        keys.insert(0, "bev")
    points = frames_dir(args.points, args.batch_size * 2)
    variants = [Variant(k, points, args.batch_size, device) for k in keys]
    reference = variants[0]
    meter = Meter(device)
    rows = {v.key: [] for v in variants}
    rows["encoder"] = []
    for i in range(args.warmup + args.steps):
        measured = [(v.key, v.step) for v in variants] + [("encoder", reference.encoder_only)]
        for key, fn in measured:
            seconds, peak = meter(lambda: fn(i))
            if i >= args.warmup:
                rows[key].append((seconds, peak))
    med = {k: (float(np.median([r[0] for r in v])), float(np.median([r[1] for r in v]))) for k, v in rows.items()}
    span = {k: spread([r[0] for r in v]) for k, v in rows.items()}

    voxels = np.median([len(f["voxels"]) for f in reference.frames])
    print(f"device {device}; batch {args.batch_size}; {args.steps} timed steps after {args.warmup} warm-up, "
          f"variants alternating; median {voxels:.0f} voxels per frame; torch threads {threads}")
    warning = load_warning()
    if warning:
        print(warning)
    base_s, base_m = med["bev"]
    enc_s, enc_m = med["encoder"]
    print("| variant | config | parameters | median step s (min-max) | time vs BEV conv3x3 | peak memory MB | "
          "memory vs BEV conv3x3 | time vs encoder | paper time | paper memory |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for v in variants:
        s, m = med[v.key]
        low, high = span[v.key][1:]
        print(f"| {v.label} | {v.cfg_name} | {v.num_params:,} | {s:.3f} ({low:.2f}-{high:.2f}) | "
              f"{s / base_s:.2f}x | {m / 2**20:.0f} | {m / max(base_m, 1):.2f}x | {s / enc_s:.2f}x | "
              f"{v.paper_time} | {v.paper_mem} |")
    low, high = span["encoder"][1:]
    print(f"| encoder alone (fwd + bwd, all voxels) | - | - | {enc_s:.3f} ({low:.2f}-{high:.2f}) | "
          f"{enc_s / base_s:.2f}x | {enc_m / 2**20:.0f} | {enc_m / max(base_m, 1):.2f}x | 1.00x | - | - |")
    ratios = []
    for key, name in (("voxel", "voxel"), ("resblock", "resblock"), ("transformer", "transformer"),
                      ("bev_sparse", "bev_sparse")):
        if key in med:
            ratios.append(f"{name}_time_ratio={med[key][0] / base_s:.3f}")
            ratios.append(f"{name}_mem_ratio={med[key][1] / max(base_m, 1):.3f}")
    print(" ".join(ratios))


if __name__ == "__main__":
    main()
