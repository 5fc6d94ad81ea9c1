r"""Split the labelled frames of nuScenes scene(s) in time into parts that share no object (a transfer study).

    python tools/split_scene.py --data data/nuscenes_0916 --version v1.0-mini --out data/real0916 \
        --part pretrain=0-13 --part validation=16-26 --part test=29-40

Input: DATA_PATH/VERSION with one-sweep info files (`tools/create_infos.py nuscenes --max_sweeps 1`) and the raw
tables (sample_annotation.json: annotation token -> instance_token). Frames are ordered by timestamp (ties by
sample token) and a part is an inclusive range of those indices; frames between parts are not used (the gap).

Parts are taken in the order given. A part loses every object of the parts given before it: each box whose
instance_token occurs in an earlier part's frames (any annotation of those samples in the tables, the ones the
infos left out included, at any range) is dropped from the labels (every per-box array of PER_BOX_KEYS) and the
points inside it, enlarged by `margin` in length, width and height (margin / 2 each side, rotated box in the lidar
frame), are cut from the scan. A kept box that loses points that way has its `num_lidar_pts` lowered by the number
of them inside its own (not enlarged) box. The first part is left as it is.

Output, per part OUT/NAME (a DATA_PATH): VERSION/<train_info> with the part's infos in time order, VERSION/<val_info>
empty (so that INFO_PATH's test list exists), and VERSION/<lidar_path> for each frame: a new float32 x 5 scan where
points were cut, else a symlink to the source file, so `lidar_path` stays the same relative path. OUT/split.json
records per part the frame indices, sample tokens, timestamps, boxes per class kept, instances, boxes and points
removed and the SHA-256 of its info files, plus a digest of the frame lists.

Only numpy and the standard library are imported (the tool runs in the devkit's environment too).
"""
import hashlib
import json
import os
import pickle
import re
import shutil
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PER_BOX_KEYS = ("gt_boxes", "gt_boxes_velocity", "velocity", "gt_names", "gt_boxes_token", "num_lidar_pts",
                "num_radar_pts")
NUM_COLUMNS = 5  # x, y, z, intensity, ring
DEFAULT_MARGIN = 0.3
DEFAULT_TRAIN_INFO = "nuscenes_infos_1sweeps_train.pkl"
DEFAULT_VAL_INFO = "nuscenes_infos_1sweeps_val.pkl"
SPLIT_FILE = "split.json"
_PART = re.compile(r"^([A-Za-z0-9][A-Za-z0-9_.-]*)=(\d+)-(\d+)$")


class SplitError(ValueError):
    """The split cannot be made as asked; the message says why."""


@dataclass(frozen=True)
class Part:
    name: str
    first: int
    last: int  # inclusive

    @property
    def indices(self):
        return list(range(self.first, self.last + 1))


def parse_part(spec):
    """'NAME=A-B' (frame indices A to B, both included) -> Part."""
    match = _PART.match(spec.strip())
    if not match:
        raise SplitError(f"--part {spec!r}: expected NAME=FIRST-LAST, e.g. pretrain=0-13 (a folder name, then frame "
                         "indices in time order, both included)")
    name, first, last = match.group(1), int(match.group(2)), int(match.group(3))
    if first > last:
        raise SplitError(f"--part {spec!r}: the range {first}-{last} is empty (FIRST must be <= LAST)")
    return Part(name, first, last)


def check_parts(parts, num_frames):
    """Refuse no parts, repeated names, ranges outside 0..num_frames-1 and overlapping ranges."""
    if not parts:
        raise SplitError("no --part given")
    names = [p.name for p in parts]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise SplitError(f"part name(s) {repeated} given more than once")
    for p in parts:
        if p.last >= num_frames:
            raise SplitError(f"part {p.name}={p.first}-{p.last} is outside the {num_frames} frames "
                             f"(indices 0-{num_frames - 1})")
    for i, a in enumerate(parts):
        for b in parts[i + 1:]:
            lo, hi = max(a.first, b.first), min(a.last, b.last)
            if lo <= hi:
                raise SplitError(f"parts {a.name}={a.first}-{a.last} and {b.name}={b.first}-{b.last} overlap at "
                                 f"frame(s) {lo}-{hi}")


def find_info_files(data_root):
    """The info files of DATA_PATH/VERSION, all of one sweep count (else the caller must name them)."""
    found = sorted(p.name for p in Path(data_root).glob("nuscenes_infos_*.pkl"))
    if not found:
        raise SplitError(f"no nuscenes_infos_*.pkl in {data_root}: build them with `tools/create_infos.py nuscenes "
                         "--max_sweeps 1 --split all`")
    counts = {re.sub(r"_[^_]*\.pkl$", "", n) for n in found}
    if len(counts) > 1:
        raise SplitError(f"{data_root} holds info files of several kinds ({found}); name the ones to split with "
                         "--infos")
    return found


def read_infos(data_root, names):
    """The infos of the named files, each sample token once (the first file that lists it)."""
    infos, seen = [], set()
    for name in names:
        path = Path(data_root) / name
        if not path.is_file():
            raise SplitError(f"{path}: no such info file")
        with open(path, "rb") as f:
            loaded = pickle.load(f)
        for info in loaded:
            missing = [k for k in ("token", "lidar_path", "timestamp", "gt_boxes_token") if k not in info]
            if missing:
                raise SplitError(f"{path}: an info lacks {missing} (build the infos with boxes)")
            if info.get("sweeps"):
                raise SplitError(f"{path}: info {info['token']} lists {len(info['sweeps'])} sweep(s); the split cuts "
                                 "points from key frames only, so build one-sweep infos (--max_sweeps 1)")
            if info["token"] not in seen:
                seen.add(info["token"])
                infos.append(info)
    return infos


def order_by_time(infos):
    return sorted(infos, key=lambda info: (float(info["timestamp"]), str(info["token"])))


def read_annotations(tables):
    """(annotation token -> instance token, sample token -> instance tokens) from sample_annotation.json."""
    path = Path(tables) / "sample_annotation.json"
    if not path.is_file():
        raise SplitError(f"{path}: no such table (--tables is the folder of the raw nuScenes *.json tables)")
    instance_of, in_sample = {}, {}
    for record in json.loads(path.read_text()):
        instance_of[record["token"]] = record["instance_token"]
        in_sample.setdefault(record["sample_token"], set()).add(record["instance_token"])
    return instance_of, in_sample


def resolve_tables(data_root, version, tables=None):
    if tables is not None:
        return Path(tables)
    for candidate in (Path(data_root) / version, Path(data_root)):
        if (candidate / "sample_annotation.json").is_file():
            return candidate
    raise SplitError(f"no sample_annotation.json in {Path(data_root) / version} or {data_root}: pass --tables")


def box_count(info):
    """Number of boxes of an info, checking that every per-box array has that length."""
    n = len(info["gt_boxes_token"])
    wrong = {k: len(info[k]) for k in PER_BOX_KEYS if k in info and len(info[k]) != n}
    if wrong:
        raise SplitError(f"info {info['token']}: per-box arrays of different lengths ({n} tokens, {wrong})")
    return n


def boxes_of(info):
    """The info's gt_boxes as float64 [N, C] (N = its box tokens; [0, 9] when it has none)."""
    n = len(info["gt_boxes_token"])
    return np.asarray(info["gt_boxes"], dtype=np.float64).reshape(n, -1) if n else np.zeros((0, 9))


def points_in_box(xyz, box, margin=0.0):
    """[N] bool: points inside box (x, y, z, l, w, h, yaw, ...) enlarged by margin in l, w and h."""
    d = np.asarray(xyz, dtype=np.float64)[:, :3] - np.asarray(box[:3], dtype=np.float64)
    c, s = np.cos(box[6]), np.sin(box[6])
    along, across = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    return ((np.abs(along) <= (box[3] + margin) / 2) & (np.abs(across) <= (box[4] + margin) / 2)
            & (np.abs(d[:, 2]) <= (box[5] + margin) / 2))


def reduce_frame(info, points, drop, margin):
    """(new info, kept points, cut mask, kept boxes whose points were cut) without the boxes where drop is True."""
    boxes = boxes_of(info)
    cut = np.zeros(len(points), dtype=bool)
    for box in boxes[drop]:
        cut |= points_in_box(points, box, margin)
    keep_boxes = ~drop
    new = dict(info)
    for key in PER_BOX_KEYS:
        if key in info:
            new[key] = np.asarray(info[key])[keep_boxes]
    lost = np.array([int((cut & points_in_box(points, box)).sum()) for box in boxes[keep_boxes]], dtype=np.int64)
    if "num_lidar_pts" in new and lost.any():
        new["num_lidar_pts"] = np.maximum(np.asarray(new["num_lidar_pts"]) - lost, 0).astype(
            np.asarray(info["num_lidar_pts"]).dtype)
    return new, points[~cut], cut, int((lost > 0).sum())


def count_boxes(infos, xy_limit=None, min_points=0):
    """{name: boxes} over infos, optionally only centres with |x|, |y| <= xy_limit and >= min_points lidar points."""
    counts = Counter()
    for info in infos:
        boxes = boxes_of(info)
        keep = np.ones(len(boxes), dtype=bool)
        if xy_limit is not None:
            keep &= (np.abs(boxes[:, 0]) <= xy_limit) & (np.abs(boxes[:, 1]) <= xy_limit)
        if min_points:
            keep &= np.asarray(info["num_lidar_pts"]).reshape(-1) >= min_points
        counts.update(str(n) for n in np.asarray(info["gt_names"])[keep])
    return dict(sorted(counts.items()))


def sha256_of(path):  # its own (datasets.io.file_sha256 is the package's): tools/split_scene.py runs this file alone
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_atomic(path, write):
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
    os.replace(tmp, path)


def _link(source, target):
    target.parent.mkdir(parents=True, exist_ok=True)
    os.symlink(Path(source).resolve(), target)


def _load_scan(path):
    points = np.fromfile(path, dtype=np.float32)
    if points.size % NUM_COLUMNS:
        raise SplitError(f"{path}: {points.size} floats is not a multiple of {NUM_COLUMNS} columns")
    return points.reshape(-1, NUM_COLUMNS)


def _split_part(frames, source_root, part_root, instance_of, seen, margin):
    """Write one part's scans; (its infos, its record of what was removed)."""
    infos, removed, boxes_removed, cut_points, rewritten, cut_kept = [], set(), Counter(), 0, 0, 0
    for info in frames:
        n = box_count(info)
        unknown = [t for t in info["gt_boxes_token"] if str(t) not in instance_of]
        if unknown:
            raise SplitError(f"info {info['token']}: box token(s) {unknown[:3]} are not in sample_annotation.json "
                             "(tables of another release?)")
        instances = np.array([instance_of[str(t)] for t in info["gt_boxes_token"]], dtype=object)
        drop = np.array([inst in seen for inst in instances], dtype=bool).reshape(n)
        source, target = source_root / info["lidar_path"], part_root / info["lidar_path"]
        if not drop.any():
            _link(source, target)
            infos.append(info)
            continue
        new, kept, cut, lost = reduce_frame(info, _load_scan(source), drop, margin)
        removed.update(instances[drop])
        boxes_removed.update(str(name) for name in np.asarray(info["gt_names"])[drop])
        cut_points, cut_kept = cut_points + int(cut.sum()), cut_kept + lost
        if cut.any():
            _write_atomic(target, lambda f: np.ascontiguousarray(kept, dtype=np.float32).tofile(f))
            rewritten += 1
        else:
            _link(source, target)
        infos.append(new)
    record = {"instances_removed": sorted(removed), "num_instances_removed": len(removed),
              "boxes_removed": int(sum(boxes_removed.values())), "boxes_removed_per_class": dict(sorted(
                  boxes_removed.items())), "points_removed": cut_points, "frames_rewritten": rewritten,
              "kept_boxes_with_points_cut": cut_kept}
    return infos, record


def _clear_previous(out, force):
    """Refuse a non-empty OUT unless force; with force, remove what an earlier split wrote there (and only that)."""
    out = Path(out)
    if not out.exists() or not any(out.iterdir()):
        return
    previous = out / SPLIT_FILE
    if not force or not previous.is_file():
        raise SplitError(f"{out} is not empty" + ("" if force else "; pass --force to replace an earlier split") +
                         ("" if previous.is_file() else f" and holds no {SPLIT_FILE} of an earlier split"))
    for name in json.loads(previous.read_text()).get("parts", {}):
        if (out / name).is_dir() and not (out / name).is_symlink():
            shutil.rmtree(out / name)
    previous.unlink()


def split_scene(data_path, version, parts, out, tables=None, info_names=None, train_info=DEFAULT_TRAIN_INFO,
                val_info=DEFAULT_VAL_INFO, margin=DEFAULT_MARGIN, count_xy=25.6, force=False):
    """Write the parts (see the module docstring) and OUT/split.json; returns the split.json dict."""
    data_root = Path(data_path) / version
    info_names = list(info_names) if info_names else find_info_files(data_root)
    frames = order_by_time(read_infos(data_root, info_names))
    parts = [parse_part(p) if isinstance(p, str) else p for p in parts]
    check_parts(parts, len(frames))
    tables = resolve_tables(data_root, version, tables)
    instance_of, in_sample = read_annotations(tables)
    out = Path(out)
    _clear_previous(out, force)
    seen, records = set(), {}
    for part in parts:
        part_frames = [frames[i] for i in part.indices]
        part_root = out / part.name / version
        infos, record = _split_part(part_frames, data_root, part_root, instance_of, seen, margin)
        for info in part_frames:
            seen.update(in_sample.get(info["token"], ()))
            seen.update(instance_of[str(t)] for t in info["gt_boxes_token"])
        records[part.name] = _part_record(part, infos, record, part_root, train_info, val_info, count_xy)
    used = {i for p in parts for i in p.indices}
    lists = {p.name: [str(frames[i]["token"]) for i in p.indices] for p in parts}
    split = {"version": version, "source": str(data_root.resolve()), "tables": str(Path(tables).resolve()),
             "source_infos": {n: sha256_of(data_root / n) for n in info_names}, "frames": len(frames),
             "margin_m": margin, "count_range": {"xy_limit_m": count_xy, "min_lidar_points": 1},
             "gap_frames": [i for i in range(len(frames)) if i not in used], "parts": records,
             "frame_list_sha256": hashlib.sha256(json.dumps(lists, sort_keys=True).encode()).hexdigest()}
    _write_atomic(out / SPLIT_FILE, lambda f: f.write((json.dumps(split, indent=1) + "\n").encode()))
    return split


def _part_record(part, infos, record, part_root, train_info, val_info, count_xy):
    """Write the part's info files; its split.json entry."""
    files = {}
    for name, content in ((train_info, infos), (val_info, [])):
        if name:
            _write_atomic(part_root / name, lambda f, c=content: pickle.dump(c, f))
            files[name] = sha256_of(part_root / name)
    return {"range": [part.first, part.last], "frame_indices": part.indices, "num_frames": len(infos),
            "sample_tokens": [str(i["token"]) for i in infos], "timestamps": [float(i["timestamp"]) for i in infos],
            "boxes_per_class": count_boxes(infos),
            "boxes_per_class_in_range": count_boxes(infos, xy_limit=count_xy, min_points=1),
            **record, "info_files_sha256": files}
