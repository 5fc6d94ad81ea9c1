"""Raw Waymo tfrecords -> OpenPCDet's processed layout, without TensorFlow.

For each `<sequence>.tfrecord` it writes DATA_PATH/PROCESSED_TAG/<sequence>/%04d.npy (float32 [N, 6]: x, y, z,
intensity, elongation, NLZ flag, vehicle frame; the five lidars in LaserName order, each with its first then its
second return) and <sequence>.pkl (one info per frame), the pkl last, so a sequence with a pkl is finished and
is skipped by the next run. Then it adds the sequences to DATA_PATH/ImageSets/<split>.txt and writes
DATA_PATH/waymo_infos_<split>.pkl (the concatenated infos of every finished sequence of the split).
"""
import os
import pickle
import time
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from .messages import LABEL_TYPE_NAMES, TOP, parse_frame
from .range_image import (RangeImageError, decode_range_image, decompress_matrix, range_image_to_points,
                          row_inclinations, transform_from_proto)
from ...records.tfrecord import TFRecordError, read_records

PROCESSED_TAG = "waymo_processed_data_v0_5_0"
NUM_CAMERAS = 5
SPLIT_OF_FOLDER = {"training": "train", "train": "train", "validation": "val", "val": "val", "testing": "test",
                   "test": "test"}


class ConversionError(ValueError):
    pass


# ------------------------------------------------------------------------------------------------ one frame

def frame_points(frame):
    """[N, 6] float32 points of every lidar and both returns, and the number of points of each lidar."""
    frame_pose = transform_from_proto(frame.pose, "frame pose") if len(frame.pose.transform) else None
    lasers = {laser.name: laser for laser in frame.lasers}
    top_pose = None
    top = lasers.get(TOP)
    if top is not None and top.ri_return1.range_image_pose_compressed:
        top_pose = decompress_matrix(top.ri_return1.range_image_pose_compressed)
        if frame_pose is None:
            raise ConversionError("the top lidar has per-pixel poses but the frame has no pose")
    per_laser = []
    for calibration in sorted(frame.context.laser_calibrations, key=lambda c: c.name):
        laser = lasers.get(calibration.name)
        chunks = []
        for ri in ((laser.ri_return1, laser.ri_return2) if laser is not None else ()):
            image = decode_range_image(ri)
            if image is None:
                continue
            extrinsic = transform_from_proto(calibration.extrinsic, f"laser {calibration.name} extrinsic")
            inclinations = row_inclinations(calibration, image.shape[0])
            pixel_pose = top_pose if calibration.name == TOP else None
            xyz, features = range_image_to_points(image[..., :4], extrinsic, inclinations, pixel_pose, frame_pose)
            chunks.append(np.concatenate([xyz, features], axis=1).astype(np.float32))
        per_laser.append(np.concatenate(chunks) if chunks else np.zeros((0, 6), np.float32))
    points = np.concatenate(per_laser) if per_laser else np.zeros((0, 6), np.float32)
    return points, [len(p) for p in per_laser]


def frame_annos(frame, pose):
    """OpenPCDet's `annos` of a frame from its laser labels ('unknown' boxes dropped)."""
    labels = [label for label in frame.laser_labels
              if 0 <= label.type < len(LABEL_TYPE_NAMES) and LABEL_TYPE_NAMES[label.type] != "unknown"]
    n = len(labels)
    box = [label.box for label in labels]
    meta = [label.metadata for label in labels]
    location = np.array([[b.center_x, b.center_y, b.center_z] for b in box], dtype=np.float64).reshape(n, 3)
    dimensions = np.array([[b.length, b.width, b.height] for b in box], dtype=np.float64).reshape(n, 3)
    heading = np.array([b.heading for b in box], dtype=np.float64).reshape(n)
    speed = np.array([[m.speed_x, m.speed_y] for m in meta], dtype=np.float64).reshape(n, 2)
    accel = np.array([[m.accel_x, m.accel_y] for m in meta], dtype=np.float64).reshape(n, 2)
    # Global-frame speeds rotated into the vehicle frame: v_vehicle = R^T v_global, R = pose[:3, :3].
    speed_vehicle = np.pad(speed, ((0, 0), (0, 1))) @ pose[:3, :3].astype(np.float64)
    gt_boxes = np.concatenate([location, dimensions, heading[:, None], speed_vehicle[:, :2]], axis=1)
    return {
        "name": np.array([LABEL_TYPE_NAMES[label.type] for label in labels], dtype="<U10"),
        "difficulty": np.array([label.detection_difficulty_level for label in labels], dtype=np.int32),
        "dimensions": dimensions, "location": location, "heading_angles": heading,
        "obj_ids": np.array([label.id for label in labels], dtype="<U64"),
        "tracking_difficulty": np.array([label.tracking_difficulty_level for label in labels], dtype=np.int32),
        "num_points_in_gt": np.array([label.num_lidar_points_in_box for label in labels], dtype=np.int64),
        "speed_global": speed, "accel_global": accel,
        "gt_boxes_lidar": gt_boxes.astype(np.float32).reshape(n, 9),
    }


def frame_info(frame, sequence_name, sample_idx, num_points_of_each_lidar):
    pose = transform_from_proto(frame.pose, "frame pose").astype(np.float32) if len(frame.pose.transform) \
        else np.eye(4, dtype=np.float32)
    cameras = list(frame.context.camera_calibrations)[:NUM_CAMERAS]
    return {
        "point_cloud": {"num_features": 5, "lidar_sequence": sequence_name, "sample_idx": sample_idx},
        "frame_id": f"{sequence_name}_{sample_idx:03d}",
        "metadata": {"context_name": frame.context.name, "timestamp_micros": int(frame.timestamp_micros)},
        "image": {f"image_shape_{j}": (int(c.height), int(c.width)) for j, c in enumerate(cameras)},
        "pose": pose,
        "num_points_of_each_lidar": [int(n) for n in num_points_of_each_lidar],
        "annos": frame_annos(frame, pose),
    }


# ------------------------------------------------------------------------------------------------ one file

def sequence_name_of(path):
    return Path(path).name[:-len(".tfrecord")] if str(path).endswith(".tfrecord") else Path(path).stem


def _atomic_write(path, write):
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
    os.replace(tmp, path)


def is_finished(seq_dir, name):
    path = seq_dir / f"{name}.pkl"
    if not path.is_file():
        return False
    try:
        with open(path, "rb") as f:
            infos = pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError):
        return False
    return all((seq_dir / f"{info['point_cloud']['sample_idx']:04d}.npy").is_file() for info in infos)


def convert_sequence(tfrecord, processed_dir, verify_crc=True):
    """Convert one tfrecord; returns {'sequence', 'frames', 'points', 'seconds', 'skipped'}."""
    start = time.time()
    name = sequence_name_of(tfrecord)
    seq_dir = Path(processed_dir) / name
    if is_finished(seq_dir, name):
        return {"sequence": name, "frames": None, "points": 0, "seconds": 0.0, "skipped": True}
    seq_dir.mkdir(parents=True, exist_ok=True)
    infos, total = [], 0
    for idx, record in enumerate(read_records(tfrecord, verify_crc=verify_crc)):
        try:
            frame = parse_frame(record)
            points, counts = frame_points(frame)
        except (RangeImageError, ConversionError) as err:
            raise ConversionError(f"{tfrecord}: frame {idx}: {err}") from err
        except Exception as err:  # a protobuf DecodeError names no file
            raise ConversionError(f"{tfrecord}: frame {idx}: not a Waymo Frame ({type(err).__name__}: {err})") \
                from err
        _atomic_write(seq_dir / f"{idx:04d}.npy", lambda f: np.save(f, points))
        infos.append(frame_info(frame, name, idx, counts))
        total += len(points)
    if not infos:
        raise ConversionError(f"{tfrecord}: no records")
    _atomic_write(seq_dir / f"{name}.pkl", lambda f: pickle.dump(infos, f))
    return {"sequence": name, "frames": len(infos), "points": total, "seconds": time.time() - start,
            "skipped": False}


def _convert_task(task):
    tfrecord, processed_dir, verify_crc = task
    try:
        return convert_sequence(tfrecord, processed_dir, verify_crc)
    except (OSError, TFRecordError, ConversionError) as err:
        return {"sequence": sequence_name_of(tfrecord), "error": str(err)}


# ------------------------------------------------------------------------------------------------ a folder

def find_tfrecords(raw):
    raw = Path(raw)
    if raw.is_file():
        return [raw]
    if not raw.is_dir():
        raise FileNotFoundError(f"--raw {raw}: no such file or directory")
    return sorted(raw.rglob("*.tfrecord"))


def _read_image_set(path):
    return [line.strip() for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def assign_splits(files, image_sets, split="auto", unlisted=None):
    """{file: split}: the given split, or (auto) the one whose ImageSets file already lists it, else the raw
    folder's name (training / validation / testing), else `unlisted`. Without `unlisted`, files that neither
    places raise ConversionError before anything is written: putting them in train would put Waymo's validation
    segments into pre-training when the split lists are missing."""
    if split != "auto":
        return {f: split for f in files}
    listed = {}
    for path in sorted(image_sets.glob("*.txt")) if image_sets.is_dir() else []:
        for line in _read_image_set(path):
            listed.setdefault(sequence_name_of(line), path.stem)
    out = {}
    for f in files:
        name = sequence_name_of(f)
        folder = next((SPLIT_OF_FOLDER[p.lower()] for p in reversed(f.parent.parts) if p.lower() in SPLIT_OF_FOLDER),
                      None)
        out[f] = listed.get(name) or folder or unlisted
    unplaced = [f for f, s in out.items() if s is None]
    if unplaced:
        raise ConversionError(unplaced_message(unplaced, len(files), image_sets))
    return out


def unplaced_message(unplaced, num_files, image_sets):
    """Why files without a split are refused, and the three ways on."""
    missing = [name for name in ("train.txt", "val.txt") if not (image_sets / name).is_file()]
    lists = (f"{image_sets} has no {' or '.join(missing)}" if missing
             else f"{image_sets}/train.txt and val.txt do not list them")
    shown = ", ".join(f.name for f in unplaced[:3]) + (", ..." if len(unplaced) > 3 else "")
    return (f"cannot tell train from val for {len(unplaced)} of {num_files} tfrecords ({shown}): {lists}, and "
            "their folders are not named training / validation / testing. Putting them in train would put "
            "Waymo's validation segments into pre-training. Copy OpenPCDet's split lists first (a fresh OpenPCDet "
            f"clone has them): mkdir -p {image_sets} && cp ../OpenPCDet/data/waymo/ImageSets/train.txt "
            f"../OpenPCDet/data/waymo/ImageSets/val.txt {image_sets}/ ; or give --raw the download's training/ "
            "and validation/ folders; or pass --unlisted train (or val, test) to put these files in that split")


def _update_image_sets(image_sets, split_of, done):
    image_sets.mkdir(parents=True, exist_ok=True)
    for split in sorted(set(split_of.values())):
        path = image_sets / f"{split}.txt"
        lines = _read_image_set(path)
        known = {sequence_name_of(line) for line in lines}
        lines += [f"{sequence_name_of(f)}.tfrecord" for f, s in split_of.items()
                  if s == split and sequence_name_of(f) in done and sequence_name_of(f) not in known]
        path.write_text("".join(f"{line}\n" for line in lines))


def _write_split_infos(out, processed_dir, image_sets, splits):
    counts = {}
    for split in splits:
        infos = []
        for line in _read_image_set(image_sets / f"{split}.txt"):
            name = sequence_name_of(line)
            pkl = processed_dir / name / f"{name}.pkl"
            if pkl.is_file():
                with open(pkl, "rb") as f:
                    infos.extend(pickle.load(f))
        _atomic_write(out / f"waymo_infos_{split}.pkl", lambda f: pickle.dump(infos, f))
        counts[split] = len(infos)
    return counts


def convert_tfrecords(raw, out, processed_tag=PROCESSED_TAG, workers=None, split="auto", verify_crc=True,
                      progress=True, log=print, unlisted=None):
    """Convert every tfrecord under `raw` into `out`; returns a summary. Finished sequences are skipped. Each file's
    split: `assign_splits` (a file no list or folder places, without `unlisted`, stops it before any work)."""
    out = Path(out)
    files = find_tfrecords(raw)
    if not files:
        raise FileNotFoundError(f"no .tfrecord files under {raw}")
    processed_dir = out / processed_tag
    image_sets = out / "ImageSets"
    split_of = assign_splits(files, image_sets, split, unlisted)
    processed_dir.mkdir(parents=True, exist_ok=True)
    todo = [f for f in files if not is_finished(processed_dir / sequence_name_of(f), sequence_name_of(f))]
    skipped = len(files) - len(todo)
    if log is not None:
        log(f"Waymo: {len(files)} tfrecords under {raw}; {skipped} already converted, {len(todo)} to convert "
            f"into {processed_dir}")
    workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    results = []
    tasks = [(f, processed_dir, verify_crc) for f in todo]
    bar = _progress_bar(len(tasks), progress)
    frames = 0
    if workers == 1:
        iterator = map(_convert_task, tasks)
        pool = None
    else:
        pool = get_context("fork" if os.name == "posix" else "spawn").Pool(workers)
        iterator = pool.imap_unordered(_convert_task, tasks)
    try:
        for result in iterator:
            results.append(result)
            frames += result.get("frames") or 0
            if bar is not None:
                bar.update()
                bar.set_postfix(frames=frames, failed=sum("error" in r for r in results))
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if bar is not None:
            bar.close()
    failed = [r for r in results if "error" in r]
    finished = {sequence_name_of(f) for f in files} - {r["sequence"] for r in failed}
    _update_image_sets(image_sets, split_of, finished)
    split_frames = _write_split_infos(out, processed_dir, image_sets, sorted(set(split_of.values())))
    converted = [r for r in results if "error" not in r and not r["skipped"]]
    summary = {"tfrecords": len(files), "converted": len(converted), "skipped": skipped, "failed": failed,
               "frames": sum(r["frames"] for r in converted), "points": sum(r["points"] for r in converted),
               "split_frames": split_frames, "out": str(out)}
    if log is not None:
        mean = summary["points"] / max(summary["frames"], 1)
        log(f"Waymo: converted {len(converted)} sequences ({summary['frames']} frames, {mean:.0f} points per "
            f"frame), skipped {skipped}, failed {len(failed)}; frames per split {split_frames}")
        for r in failed:
            log(f"  FAILED {r['sequence']}: {r['error']}")
    return summary


def _progress_bar(total, enabled):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc="Waymo tfrecords", unit="file")
