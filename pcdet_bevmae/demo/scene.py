"""Ray-cast LiDAR scenes: a spinning multi-beam sensor over a ground plane with box-shaped objects.

Frames are written either in OpenPCDet's processed-Waymo layout (``write_waymo_processed``) or as
a folder of raw scans (``write_folder``). Coordinates are the vehicle frame: ground at z = 0, the
sensor on the z axis at ``sensor_height``, heading measured counter-clockwise from +x.
"""
import pickle
from pathlib import Path

import numpy as np
from tqdm import tqdm

LABELLED = ("Vehicle", "Pedestrian", "Cyclist")
WALL = "Wall"
# Material index per hit: labelled classes and walls by name, then the ground.
MATERIALS = LABELLED + (WALL, "Ground")
GROUND = len(MATERIALS) - 1
MATERIAL_INTENSITY = np.array([0.8, 0.35, 0.6, 0.5, 0.2])
NO_HIT, GROUND_HIT = -2, -1

# (low, high) of (l, w, h) in metres.
SIZES = {
    "Vehicle": ((3.9, 1.75, 1.45), (5.2, 2.1, 1.85)),
    "Truck": ((6.0, 2.3, 2.5), (10.0, 2.6, 3.5)),
    "Pedestrian": ((0.6, 0.6, 1.55), (1.0, 1.0, 1.95)),
    "Cyclist": ((1.6, 0.6, 1.5), (2.0, 0.8, 1.9)),
    "Wall": ((8.0, 0.3, 2.5), (40.0, 1.5, 12.0)),
}
LANES_Y = (-7.2, -3.6, 0.0, 3.6, 7.2)
DROPOUT_NEAR, DROPOUT_FAR = 0.02, 0.5
INTENSITY_FALLOFF_M = 60.0
IMAGE_SHAPES = ((1280, 1920),) * 3 + ((886, 1920),) * 2


# ----------------------------------------------------------------------------- sensor and rays

def beam_angles(num_beams, azimuth_steps, vertical_fov):
    """Elevations (top beam first) and azimuths (starting at 0 = +x), in radians."""
    low, high = np.deg2rad(vertical_fov)
    elevations = np.linspace(high, low, num_beams)
    azimuths = np.arange(azimuth_steps) * (2 * np.pi / azimuth_steps)
    return elevations, azimuths


def ray_directions(elevations, azimuths):
    """Unit directions, shape (num_beams, azimuth_steps, 3)."""
    ce, se = np.cos(elevations)[:, None], np.sin(elevations)[:, None]
    ca, sa = np.cos(azimuths)[None, :], np.sin(azimuths)[None, :]
    return np.stack(np.broadcast_arrays(ce * ca, ce * sa, se * np.ones_like(ca)), axis=-1)


def ground_distance(dirs, sensor_height):
    """Distance along each ray to the plane z = 0; inf for rays that do not point down."""
    dz = dirs[..., 2]
    with np.errstate(divide="ignore"):
        return np.where(dz < 0, sensor_height / -dz, np.inf)


def ray_box_distances(origin, dirs, center, dims, heading):
    """Entry and exit distances of rays ``origin + t * dirs`` through one oriented box.

    Slab method in the box frame. Returns (t_enter, t_exit), both inf where the ray misses the box
    or starts inside it.
    """
    c, s = np.cos(heading), np.sin(heading)
    rel = np.asarray(origin, float) - center
    o = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]])
    d = np.stack([c * dirs[..., 0] + s * dirs[..., 1], -s * dirs[..., 0] + c * dirs[..., 1],
                  dirs[..., 2]], axis=-1)
    # A zero component would give 0/0 for a ray on a slab plane; a tiny one gives +-huge instead.
    d = np.where(d == 0, 1e-12, d)
    half = np.asarray(dims, float) / 2
    t1, t2 = (-half - o) / d, (half - o) / d
    t_enter = np.minimum(t1, t2).max(axis=-1)
    t_exit = np.maximum(t1, t2).min(axis=-1)
    hit = (t_exit >= t_enter) & (t_enter > 0)
    return np.where(hit, t_enter, np.inf), np.where(hit, t_exit, np.inf)


def _azimuth_columns(center, dims, heading, azimuth_steps):
    """Azimuth columns whose rays can reach the box footprint (the sensor is outside it)."""
    corners = _footprint_corners(center[0], center[1], dims[0] / 2, dims[1] / 2, heading)
    mid = np.arctan2(center[1], center[0])
    rel = np.angle(np.exp(1j * (np.arctan2(corners[:, 1], corners[:, 0]) - mid)))
    step = 2 * np.pi / azimuth_steps
    first = int(np.floor((mid + rel.min()) / step)) - 1
    last = int(np.ceil((mid + rel.max()) / step)) + 1
    return np.arange(first, last + 1) % azimuth_steps


def cast_scan(dirs, sensor_height, objects, max_range):
    """Nearest hit per ray of a (beams, azimuths, 3) grid against the ground and all objects.

    Returns (t_hit, t_exit, hit_id): distance to the hit, distance to where the ray leaves the hit
    box (inf for the ground), and the object index, GROUND_HIT or NO_HIT.
    """
    origin = np.array([0.0, 0.0, sensor_height])
    t_hit = np.broadcast_to(ground_distance(dirs, sensor_height), dirs.shape[:2]).copy()
    hit_id = np.where(np.isfinite(t_hit), GROUND_HIT, NO_HIT)
    t_exit = np.full(dirs.shape[:2], np.inf)
    for k, (center, dims, heading) in enumerate(
            zip(objects["location"], objects["dimensions"], objects["heading_angles"])):
        cols = _azimuth_columns(center, dims, heading, dirs.shape[1])
        t_in, t_out = ray_box_distances(origin, dirs[:, cols], center, dims, heading)
        closer = t_in < t_hit[:, cols]
        t_hit[:, cols] = np.where(closer, t_in, t_hit[:, cols])
        t_exit[:, cols] = np.where(closer, t_out, t_exit[:, cols])
        hit_id[:, cols] = np.where(closer, k, hit_id[:, cols])
    hit_id[t_hit > max_range] = NO_HIT
    return t_hit, t_exit, hit_id


# ----------------------------------------------------------------------------- object layout

def _footprint_corners(cx, cy, half_l, half_w, heading):
    c, s = np.cos(heading), np.sin(heading)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [half_l, half_w]
    return local @ np.array([[c, s], [-s, c]]) + [cx, cy]


def _rectangles_overlap(rect, others):
    """Separating-axis test of one footprint (cx, cy, half_l, half_w, heading) against many."""
    if len(others) == 0:
        return False
    a = _footprint_corners(*rect)
    b = np.stack([_footprint_corners(*r) for r in others])  # (n, 4 corners, 2)
    headings = np.stack(np.broadcast_arrays(rect[4], np.asarray(others)[:, 4]), -1)  # (n, 2)
    length_axes = np.stack([np.cos(headings), np.sin(headings)], -1)
    axes = np.concatenate([length_axes, length_axes[..., ::-1] * [-1, 1]], axis=1)  # (n, 4, 2)
    pa = np.einsum("cd,nad->nac", a, axes)
    pb = np.einsum("ncd,nad->nac", b, axes)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return bool((~separated.any(-1)).any())


def _distance_to_path(rect, path):
    """Smallest distance from the points ``path`` (P, 2) to a footprint."""
    cx, cy, half_l, half_w, heading = rect
    c, s = np.cos(heading), np.sin(heading)
    dx, dy = path[:, 0] - cx, path[:, 1] - cy
    local = np.abs(np.stack([c * dx + s * dy, -s * dx + c * dy], -1)) - [half_l, half_w]
    return np.linalg.norm(np.maximum(local, 0), axis=1).min()


def _propose(rng, kind, extent, path_length):
    """A random (dims, x, y, heading) for one object of ``kind``, laid out along a street on x."""
    size = "Truck" if kind == "Vehicle" and rng.random() < 0.1 else kind
    dims = rng.uniform(*SIZES[size])
    x = rng.uniform(-extent, extent + path_length)
    along = rng.choice([0.0, np.pi])
    if rng.random() < 0.3:  # anywhere, any orientation
        return dims, x, rng.uniform(-extent, extent), rng.uniform(-np.pi, np.pi)
    side = rng.choice([-1.0, 1.0])
    if kind == "Vehicle":
        y = rng.choice(LANES_Y + (-10.5, 10.5)) + rng.normal(0, 0.2)
        return dims, x, y, along + rng.normal(0, 0.03)
    if kind == "Cyclist":
        return dims, x, side * rng.uniform(8.5, 9.5), along + rng.normal(0, 0.05)
    if kind == "Pedestrian":
        return dims, x, side * rng.uniform(12.0, 15.0), rng.uniform(-np.pi, np.pi)
    # Building fronts beyond the sidewalk, roughly parallel to the street.
    return dims, x, side * (rng.uniform(16.0, 40.0) + dims[1] / 2), rng.normal(0, 0.1)


def sample_objects(rng, path_length=0.0, extent=70.0, clear_radius=2.5, margin=0.3,
                   counts=None, tries=20):
    """Random non-overlapping boxes around a straight ego path from (0, 0) to (path_length, 0).

    Every box keeps ``clear_radius`` metres from the path. ``counts`` maps class name to how many
    to try to place (default: a random street scene). Returns a dict with ``name`` (including
    'Wall'), ``location`` (z = h / 2), ``dimensions`` (l, w, h) and ``heading_angles``.
    """
    if counts is None:
        counts = {WALL: rng.integers(8, 16), "Vehicle": rng.integers(12, 30),
                  "Cyclist": rng.integers(0, 5), "Pedestrian": rng.integers(4, 16)}
    along = np.linspace(0.0, path_length, int(np.ceil(path_length / 0.5)) + 1)
    path = np.stack([along, np.zeros_like(along)], -1)
    names, boxes, rects = [], [], []
    for kind, count in counts.items():
        for _ in range(int(count)):
            for _ in range(tries):
                dims, x, y, heading = _propose(rng, kind, extent, path_length)
                rect = (x, y, dims[0] / 2, dims[1] / 2, heading)
                padded = (x, y, dims[0] / 2 + margin, dims[1] / 2 + margin, heading)
                if _distance_to_path(rect, path) > clear_radius and not _rectangles_overlap(padded, rects):
                    names.append(kind)
                    boxes.append([x, y, dims[2] / 2, *dims, (heading + np.pi) % (2 * np.pi) - np.pi])
                    rects.append(padded)
                    break
    boxes = np.array(boxes, dtype=np.float64).reshape(-1, 7)
    return {"name": np.array(names, dtype="<U10"), "location": boxes[:, :3],
            "dimensions": boxes[:, 3:6], "heading_angles": boxes[:, 6]}


def _check_clear_of_sensor(objects):
    for center, dims, heading in zip(objects["location"], objects["dimensions"], objects["heading_angles"]):
        if _distance_to_path((center[0], center[1], dims[0] / 2, dims[1] / 2, heading), np.zeros((1, 2))) <= 0:
            raise ValueError(f"box at {center} covers the sensor")


# ----------------------------------------------------------------------------- returns

def _noisy_ranges(rng, t_hit, t_exit, labelled_hit, range_noise):
    """Range of each return after noise.

    Returns from labelled objects are pushed into the box instead of both ways, so every such point
    lies inside its label box (as annotators draw boxes enclosing the returns) and num_points_in_gt
    equals a point-in-box count. The push is at least 1 mm and at most half the chord.
    """
    if range_noise <= 0:
        return t_hit
    noise = np.clip(rng.normal(0.0, range_noise, t_hit.shape), -3 * range_noise, 3 * range_noise)
    inward = np.minimum(np.maximum(np.abs(noise), 1e-3), 0.5 * (t_exit - t_hit))
    return t_hit + np.where(labelled_hit, inward, noise)


def _intensity(rng, material, ranges):
    base = MATERIAL_INTENSITY[material] * rng.gamma(4.0, 0.25, ranges.shape)
    value = base * np.exp(-ranges / INTENSITY_FALLOFF_M)
    # Retro-reflectors (plates, lights) on vehicles give the rare strong returns.
    retro = (material == MATERIALS.index("Vehicle")) & (rng.random(ranges.shape) < 0.015)
    value = np.where(retro, rng.uniform(2.5, 5.0, ranges.shape), value)
    return np.clip(value, 0.0, 5.0)


def _elongation(rng, ranges, max_range):
    return np.clip(rng.exponential(0.08, ranges.shape) + 0.25 * ranges / max_range, 0.0, 1.5)


def make_scene(rng, num_beams=64, azimuth_steps=2650, vertical_fov=(-17.6, 2.4), sensor_height=1.9,
               max_range=75.0, range_noise=0.02, dropout=True, nlz_fraction=0.01, objects=None):
    """Ray-cast one LiDAR sweep.

    ``objects`` is a dict as returned by ``sample_objects`` (the default draws one with ``rng``);
    boxes named 'Wall' are cast but not labelled. Returns ``(points, boxes)``: points (N, 6) float32
    x, y, z, intensity, elongation, NLZ_flag (-1, or 1 for a random ``nlz_fraction``), and boxes,
    a dict of the labelled objects with ``name``, ``location``, ``dimensions``, ``heading_angles``,
    ``gt_boxes_lidar`` (K, 9) and ``num_points_in_gt``.
    """
    if objects is None:
        objects = sample_objects(rng)
    _check_clear_of_sensor(objects)
    names = np.asarray(objects["name"])
    material = np.append([MATERIALS.index(n) for n in names], GROUND).astype(int)
    labelled = np.append(names != WALL, False)

    dirs = ray_directions(*beam_angles(num_beams, azimuth_steps, vertical_fov))
    t_hit, t_exit, hit_id = cast_scan(dirs, sensor_height, objects, max_range)
    keep = hit_id != NO_HIT
    if dropout:
        drop_p = DROPOUT_NEAR + (DROPOUT_FAR - DROPOUT_NEAR) * (np.where(keep, t_hit, 0) / max_range) ** 2
        keep &= rng.random(keep.shape) >= drop_p
    t_hit, t_exit, hit_id, dirs = t_hit[keep], t_exit[keep], hit_id[keep], dirs[keep]

    ranges = _noisy_ranges(rng, t_hit, t_exit, labelled[hit_id], range_noise)
    inside = ranges <= max_range
    ranges, hit_id, dirs = ranges[inside], hit_id[inside], dirs[inside]
    mat = material[hit_id]  # hit_id -1 (ground) picks the last entry
    xyz = dirs * ranges[:, None] + [0.0, 0.0, sensor_height]
    nlz = np.where(rng.random(len(ranges)) < nlz_fraction, 1.0, -1.0)
    points = np.column_stack([xyz, _intensity(rng, mat, ranges), _elongation(rng, ranges, max_range), nlz])

    counts = np.bincount(hit_id[hit_id >= 0], minlength=len(names))
    return points.astype(np.float32), _labels(objects, names != WALL, counts)


def _labels(objects, mask, counts):
    loc = np.asarray(objects["location"], np.float64)[mask].reshape(-1, 3)
    dims = np.asarray(objects["dimensions"], np.float64)[mask].reshape(-1, 3)
    heading = np.asarray(objects["heading_angles"], np.float64)[mask].reshape(-1)
    gt = np.concatenate([loc, dims, heading[:, None], np.zeros((len(loc), 2))], axis=1)
    return {"name": np.asarray(objects["name"])[mask].astype("<U10"), "location": loc,
            "dimensions": dims, "heading_angles": heading, "gt_boxes_lidar": gt.astype(np.float32),
            "num_points_in_gt": counts[mask].astype(np.int64)}


# ----------------------------------------------------------------------------- writers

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
