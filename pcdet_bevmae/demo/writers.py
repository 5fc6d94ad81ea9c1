"""Demo datasets of ray-cast scenes (scene.py): OpenPCDet's processed-Waymo layout (``write_waymo_processed``)
or a folder of raw scans (``write_folder``)."""
import pickle
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .scene import IMAGE_SHAPES, WALL, make_scene, sample_objects

def _progress(total, enabled, desc):
    return tqdm(total=total, disable=not enabled, desc=desc, unit="frame")


def _yaw_pose(yaw, x, y):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


def _objects_in_vehicle_frame(world, ego_x):
    """The sequence frame is frame 0's vehicle frame and the ego drives straight along +x."""
    shifted = dict(world)
    shifted["location"] = world["location"] - [ego_x, 0.0, 0.0]
    return shifted


def _frame_annos(boxes, obj_ids, max_range):
    keep = np.linalg.norm(boxes["location"][:, :2], axis=1) <= max_range
    k = int(keep.sum())
    annos = {key: boxes[key][keep] for key in
             ("name", "dimensions", "location", "heading_angles", "num_points_in_gt", "gt_boxes_lidar")}
    annos.update(difficulty=np.zeros(k, np.int32), tracking_difficulty=np.zeros(k, np.int32),
                 obj_ids=np.asarray(obj_ids)[keep], speed_global=np.zeros((k, 2), np.float32),
                 accel_global=np.zeros((k, 2), np.float32))
    return annos


def _frame_info(seq_name, idx, pose, timestamp, num_points):
    return {
        "point_cloud": {"num_features": 5, "lidar_sequence": seq_name, "sample_idx": idx},
        "frame_id": f"{seq_name}_{idx:03d}",
        "metadata": {"context_name": seq_name, "timestamp_micros": int(timestamp)},
        "image": {f"image_shape_{i}": shape for i, shape in enumerate(IMAGE_SHAPES)},
        "pose": pose.astype(np.float32),
        "num_points_of_each_lidar": [int(num_points), 0, 0, 0, 0],
    }


def sequence_name(index):
    return f"segment-demo{index:03d}_with_camera_labels"


def _write_sequence(seq_dir, seq_name, rng, num_frames, with_annos, scene_kwargs, bar):
    step = rng.uniform(0.5, 1.5)  # metres per frame, i.e. 5-15 m/s at 10 Hz
    world = sample_objects(rng, path_length=step * max(num_frames - 1, 0))
    labelled_ids = [rng.bytes(8).hex() for n in world["name"] if n != WALL]
    global_from_seq = _yaw_pose(rng.uniform(-np.pi, np.pi), *rng.uniform(-2000, 2000, 2))
    start_us = 1_500_000_000_000_000 + int(rng.integers(0, 10**12))
    max_range = scene_kwargs.get("max_range", 75.0)
    infos, total = [], 0
    for idx in range(num_frames):
        ego_x = idx * step
        points, boxes = make_scene(rng, objects=_objects_in_vehicle_frame(world, ego_x), **scene_kwargs)
        np.save(seq_dir / f"{idx:04d}.npy", points)
        pose = global_from_seq @ _yaw_pose(0.0, ego_x, 0.0)
        info = _frame_info(seq_name, idx, pose, start_us + idx * 100_000, len(points))
        if with_annos:
            info["annos"] = _frame_annos(boxes, labelled_ids, max_range)
        infos.append(info)
        total += len(points)
        bar.update()
    with open(seq_dir / f"{seq_name}.pkl", "wb") as f:
        pickle.dump(infos, f)
    return total


def write_waymo_processed(out_dir, num_sequences, frames_per_sequence, seed, with_annos=True,
                          num_beams=64, azimuth_steps=2650, processed_tag="waymo_processed_data_v0_5_0",
                          progress=True, **scene_kwargs):
    """Write sequences in OpenPCDet's processed-Waymo layout under ``out_dir``.

    ``frames_per_sequence`` is an int or one int per sequence. Objects are static in the global
    frame within a sequence while the ego drives forward. Returns a summary dict with
    ``sequences``, ``num_frames`` and ``mean_points``.
    """
    out_dir = Path(out_dir)
    frames = ([int(frames_per_sequence)] * num_sequences if np.isscalar(frames_per_sequence)
              else [int(n) for n in frames_per_sequence])
    if len(frames) != num_sequences:
        raise ValueError("frames_per_sequence must be an int or have num_sequences entries")
    names = [sequence_name(i) for i in range(num_sequences)]
    _write_image_sets(out_dir / "ImageSets", names)
    scene_kwargs.update(num_beams=num_beams, azimuth_steps=azimuth_steps)
    total = 0
    with _progress(sum(frames), progress, "demo scenes") as bar:
        for i, (name, n) in enumerate(zip(names, frames)):
            seq_dir = out_dir / processed_tag / name
            seq_dir.mkdir(parents=True, exist_ok=True)
            rng = np.random.default_rng([seed, i])
            total += _write_sequence(seq_dir, name, rng, n, with_annos, scene_kwargs, bar)
    return {"sequences": names, "num_frames": sum(frames), "mean_points": total / max(sum(frames), 1)}


def _write_image_sets(image_sets, names):
    image_sets.mkdir(parents=True, exist_ok=True)
    train = names[:-1] if len(names) >= 2 else names
    val = names[-1:]
    for split, seqs in (("train", train), ("val", val)):
        (image_sets / f"{split}.txt").write_text("".join(f"{s}.tfrecord\n" for s in seqs))


def write_folder(out_dir, num_frames, seed, fmt="bin", num_features=5, num_beams=64, azimuth_steps=2650,
                 progress=True, **scene_kwargs):
    """Write independent scans ``000000.bin`` (raw float32) or ``.npy``, columns x, y, z, intensity,
    elongation, NLZ_flag truncated to ``num_features``. Returns ``num_frames`` and ``mean_points``."""
    if fmt not in ("bin", "npy"):
        raise ValueError(f"fmt must be 'bin' or 'npy', not {fmt!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    total = 0
    with _progress(num_frames, progress, "demo scans") as bar:
        for i in range(num_frames):
            rng = np.random.default_rng([seed, i])
            points, _ = make_scene(rng, num_beams=num_beams, azimuth_steps=azimuth_steps, **scene_kwargs)
            points = np.ascontiguousarray(points[:, :num_features])
            path = out_dir / f"{i:06d}.{fmt}"
            if fmt == "bin":
                points.tofile(path)
            else:
                np.save(path, points)
            total += len(points)
            bar.update()
    return {"num_frames": num_frames, "mean_points": total / max(num_frames, 1)}
