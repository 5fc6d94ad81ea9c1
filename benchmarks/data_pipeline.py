"""Time per frame of each stage of the pre-training data pipeline, in one process (= one DataLoader worker).

    python benchmarks/data_pipeline.py --cfg_file cfgs/waymo/bevmae_pretrain.yaml --points DIR [--frames N]

DIR holds `.npy` / `.bin` scans with the columns of the config's src_feature_list (x, y, z, intensity,
elongation for Waymo), or is a processed-Waymo DATA_PATH. Without --points, Waymo-sized frames (~150k points)
are generated into a temporary folder first. Prints a table of median milliseconds per frame.
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scan_frames import frames_dir  # noqa: E402
from pcdet_bevmae.config import cfg_from_yaml_file  # noqa: E402
from pcdet_bevmae.datasets import build_dataset  # noqa: E402
from pcdet_bevmae.processor.sample_rng import RNG_KEY, make_rng_key  # noqa: E402


def parse_args():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cfg_file", default="cfgs/waymo/bevmae_pretrain.yaml")
    parser.add_argument("--points", default=None, help="folder of scans or processed-Waymo root")
    parser.add_argument("--frames", type=int, default=20)
    return parser.parse_args()


def build(cfg_file, points):
    cfg = cfg_from_yaml_file(cfg_file)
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

    by_name = {q.keywords["config"].NAME: q for q in dataset.data_processor.data_processor_queue}
    t = time.perf_counter()
    for name in ("mask_points_and_boxes_outside_range", "shuffle_points"):
        if name in by_name:
            data = by_name[name](data_dict=data)
    stages["range + shuffle"] = time.perf_counter() - t

    t = time.perf_counter()
    data = by_name["transform_points_to_voxels"](data_dict=data)
    stages["voxelize"] = time.perf_counter() - t

    t = time.perf_counter()
    data = by_name["bev_mae_masking"](data_dict=data)
    stages["mask + targets"] = time.perf_counter() - t
    return stages, len(data["points"]), len(data["voxels"])


def main():
    args = parse_args()
    torch.set_num_threads(1)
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
    med = {n: 1000 * float(np.median([r[n] for r in rows])) for n in names}
    print(f"config {args.cfg_file}; {frames} frames; median {np.median([s[0] for s in sizes]):.0f} points and "
          f"{np.median([s[1] for s in sizes]):.0f} voxels per frame in range; one process, torch threads 1")
    print(f"| {'stage':<16} | ms / frame (median) |")
    print(f"|{'-' * 18}|{'-' * 21}|")
    for name in names:
        print(f"| {name:<16} | {med[name]:>19.1f} |")
    total = sum(med.values())
    print(f"| {'total':<16} | {total:>19.1f} |")
    print(f"voxelize + mask + targets: {med['voxelize'] + med['mask + targets']:.1f} ms per frame")


if __name__ == "__main__":
    main()
