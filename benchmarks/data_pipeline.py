"""Time per frame of each stage of the pre-training data pipeline, in one process (= one DataLoader worker).

    python benchmarks/data_pipeline.py --cfg_file cfgs/waymo/bevmae_pretrain.yaml --points DIR [--frames N]
        [--threads 1]

DIR holds `.npy` / `.bin` scans with the columns of the config's src_feature_list (x, y, z, intensity,
elongation for Waymo), or is a processed-Waymo DATA_PATH. Without --points, Waymo-sized frames (~150k points)
are generated into a temporary folder first. Prints a table of median milliseconds per frame.
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_common import add_threads_arg, load_warning, pin_threads, run_processor_steps  # noqa: E402
from scan_frames import frames_dir  # noqa: E402
from pcdet_bevmae.schema import load_config  # noqa: E402
from pcdet_bevmae.datasets import build_dataset  # noqa: E402
from pcdet_bevmae.processor.sample_rng import RNG_KEY, make_rng_key  # noqa: E402


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cfg_file", default="cfgs/waymo/bevmae_pretrain.yaml")
    parser.add_argument("--points", default=None, help="folder of scans or processed-Waymo root")
    parser.add_argument("--frames", type=int, default=20)
    add_threads_arg(parser, default=1)   # a DataLoader worker's view
    return parser.parse_args()


def build(cfg_file, points):
    cfg = load_config(cfg_file, validate=False)
    path = Path(points)
    if not (path / "ImageSets").is_dir():
        cfg.DATA_CONFIG.DATASET = "FolderDataset"
    cfg.DATA_CONFIG.DATA_PATH = str(path)
    cfg.DATA_CONFIG.SAMPLED_INTERVAL = {"train": 1, "test": 1}
    return build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)


def time_frame(dataset, index):
    stages = {}
    t = time.perf_counter()
    data = dataset.get_sample(index)
    data[RNG_KEY] = make_rng_key(0, 0, index)
    stages["load"] = time.perf_counter() - t

    t = time.perf_counter()
    data = dataset.data_augmentor.forward(data)
    data = dataset.point_feature_encoder.forward(data)
    stages["augment"] = time.perf_counter() - t

    processor = dataset.data_processor
    t = time.perf_counter()
    data = run_processor_steps(processor, data, stop_before="transform_points_to_voxels")
    stages["range + shuffle"] = time.perf_counter() - t

    t = time.perf_counter()
    data = run_processor_steps(processor, data, start="transform_points_to_voxels", stop_before="bev_mae_masking")
    stages["voxelize"] = time.perf_counter() - t

    t = time.perf_counter()
    data = run_processor_steps(processor, data, start="bev_mae_masking")
    stages["mask + targets"] = time.perf_counter() - t
    return stages, len(data["points"]), len(data["voxels"])


def main():
    args = parse_args()
    threads = pin_threads(args.threads)
    points = frames_dir(args.points, args.frames)
    dataset = build(args.cfg_file, points)
    frames = min(args.frames, len(dataset))
    time_frame(dataset, 0)  # warm-up: voxel generator construction, numba/numpy first calls
    rows, sizes = [], []
    for i in range(frames):
        stages, n_points, n_voxels = time_frame(dataset, i)
        rows.append(stages)
        sizes.append((n_points, n_voxels))
    names = list(rows[0])
    ms = {n: [1000 * r[n] for r in rows] for n in names}
    print(f"config {args.cfg_file}; {frames} frames; median {np.median([s[0] for s in sizes]):.0f} points and "
          f"{np.median([s[1] for s in sizes]):.0f} voxels per frame in range; one process, torch threads {threads}")
    warning = load_warning()
    if warning:
        print(warning)
    print(f"| {'stage':<16} | ms / frame: median | min | max |")
    print(f"|{'-' * 18}|{'-' * 20}|-----|-----|")
    for name in names:
        print(f"| {name:<16} | {np.median(ms[name]):>18.1f} | {min(ms[name]):.1f} | {max(ms[name]):.1f} |")
    total = sum(float(np.median(v)) for v in ms.values())
    print(f"| {'total':<16} | {total:>18.1f} | | |")
    print(f"voxelize + mask + targets: {np.median(ms['voxelize']) + np.median(ms['mask + targets']):.1f} ms per frame")


if __name__ == "__main__":
    main()
