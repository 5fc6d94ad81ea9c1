"""Ray-cast LiDAR scenes: a spinning multi-beam sensor over a ground plane with box-shaped objects.

`make_scene` casts one scan and its box labels; writers.py writes sequences of them as datasets. Coordinates are
the vehicle frame: ground at z = 0, the sensor on the z axis at ``sensor_height``, heading measured
counter-clockwise from +x.
"""
import numpy as np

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
