"""KITTI object-detection geometry: calib files, the LiDAR -> rectified camera -> image projection and the
camera-2 field-of-view mask, the image size from a PNG header, and label_2 lines as LiDAR-frame boxes.

Conventions are OpenPCDet's (facts of its KITTI tools, implemented here):
- calib/<id>.txt lines `KEY: v v v ...`; P2 is 3 x 4 (camera 2, rectified), R0_rect 3 x 3, Tr_velo_to_cam 3 x 4.
- LiDAR -> rect: p_rect = R0_rect (Tr_velo_to_cam [p; 1]); rect -> LiDAR is its inverse.
- image: (u, v, w) = P2 [p_rect; 1], depth d = w - P2[2, 3] (the rect z), pixel (u / d, v / d) (OpenPCDet divides
  by d, not w: they differ by P2[2, 3], about 3 mm in KITTI, up to a pixel at the image edge); a point is in the
  field of view when 0 <= u / d < width, 0 <= v / d < height and d >= 0 (OpenPCDet's `FOV_POINTS_ONLY`).
- label_2 line: type, truncated, occluded, alpha, bbox (4), h, w, l, location x, y, z (rect frame, bottom centre of
  the box), rotation_y[, score]. LiDAR box: centre = rect_to_lidar(location) raised by h / 2, (dx, dy, dz) =
  (l, w, h), heading = -(pi / 2 + rotation_y). `DontCare` lines are dropped.
"""
import struct

import numpy as np

CALIB_KEYS = {"P2": (3, 4), "R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4)}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
LABEL_FIELDS = (15, 16)  # without / with a score
IGNORED_NAMES = ("DontCare",)


class KittiFileError(ValueError):
    """A calib, label or image file that cannot be used; the message names the file and what is wrong."""

    def __init__(self, path, reason):
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = str(path), reason


def read_calib(path):
    """{P2 [3, 4], R0_rect [3, 3], Tr_velo_to_cam [3, 4]} (float64) of a KITTI object calib file."""
    try:
        text = open(path).read()
    except (OSError, UnicodeDecodeError) as err:
        raise KittiFileError(path, f"unreadable calib file ({type(err).__name__}: {err})") from err
    values = {}
    for line in text.splitlines():
        key, sep, rest = line.partition(":")
        if sep and key.strip() in CALIB_KEYS:
            values[key.strip()] = rest.split()
    calib = {}
    for key, shape in CALIB_KEYS.items():
        if key not in values:
            raise KittiFileError(path, f"calib file has no '{key}:' line (a KITTI object calib lists P0-P3, R0_rect, "
                                       "Tr_velo_to_cam, Tr_imu_to_velo)")
        try:
            numbers = np.array([float(v) for v in values[key]], dtype=np.float64)
        except ValueError as err:
            raise KittiFileError(path, f"calib '{key}' holds a non-number ({err})") from err
        if numbers.size != shape[0] * shape[1]:
            raise KittiFileError(path, f"calib '{key}' has {numbers.size} values, expected {shape[0] * shape[1]}")
        calib[key] = numbers.reshape(shape)
    return calib


def calib_from_info(info_calib):
    """The calib of an OpenPCDet info (`info['calib']`: 4 x 4 P2, R0_rect, Tr_velo_to_cam) in read_calib's form."""
    return {key: np.asarray(info_calib[key], dtype=np.float64)[:rows, :cols]
            for key, (rows, cols) in CALIB_KEYS.items()}


def _velo_to_rect_4x4(calib):
    out = np.eye(4)
    out[:3, :4] = calib["R0_rect"] @ calib["Tr_velo_to_cam"]
    return out


def lidar_to_rect(xyz, calib):
    """[N, 3] LiDAR points in the rectified camera frame (float64)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return xyz @ calib["Tr_velo_to_cam"][:, :3].T @ calib["R0_rect"].T \
        + calib["R0_rect"] @ calib["Tr_velo_to_cam"][:, 3]


def rect_to_lidar(xyz_rect, calib):
    """[N, 3] rectified-camera points in the LiDAR frame (float64)."""
    inverse = np.linalg.inv(_velo_to_rect_4x4(calib))
    xyz_rect = np.asarray(xyz_rect, dtype=np.float64).reshape(-1, 3)
    return xyz_rect @ inverse[:3, :3].T + inverse[:3, 3]


def rect_to_image(xyz_rect, calib):
    """(pixels [N, 2] (u, v), depth [N]) of rectified-camera points through P2, as OpenPCDet projects them."""
    p2 = calib["P2"]
    uvw = np.asarray(xyz_rect, dtype=np.float64) @ p2[:, :3].T + p2[:, 3]
    depth = uvw[:, 2] - p2[2, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = uvw[:, :2] / depth[:, None]
    return pixels, depth


def fov_mask(xyz, calib, image_shape):
    """[N] bool: the LiDAR points whose projection falls inside camera 2's image of (height, width), in front."""
    height, width = image_shape
    pixels, depth = rect_to_image(lidar_to_rect(xyz, calib), calib)
    with np.errstate(invalid="ignore"):
        inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < height)
    return inside & (depth >= 0)


def png_shape(path):
    """(height, width) from a PNG file's IHDR chunk (the first 24 bytes), without decoding the image."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as err:
        raise KittiFileError(path, f"unreadable image ({type(err).__name__}: {err})") from err
    if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise KittiFileError(path, "not a PNG image (no PNG signature and IHDR header); its size gives the "
                                   "field of view: replace the file, or remove it to use DATA_CONFIG.IMAGE_SHAPE")
    width, height = struct.unpack(">II", head[16:24])
    return int(height), int(width)


def parse_label_line(line, path, number):
    """One label_2 line as a dict (name, truncated, occluded, alpha, bbox, h, w, l, location, rotation_y)."""
    fields = line.split()
    if len(fields) not in LABEL_FIELDS:
        raise KittiFileError(path, f"line {number}: {len(fields)} fields, expected 15 (type, truncated, occluded, "
                                   "alpha, bbox x4, h, w, l, x, y, z, rotation_y) or 16 (with a score)")
    try:
        values = [float(v) for v in fields[1:15]]
    except ValueError as err:
        raise KittiFileError(path, f"line {number}: {err}") from err
    return {"name": fields[0], "truncated": values[0], "occluded": int(values[1]), "alpha": values[2],
            "bbox": values[3:7], "h": values[7], "w": values[8], "l": values[9], "location": values[10:13],
            "rotation_y": values[13]}


def read_label(path):
    """The objects of a label_2 file, DontCare dropped."""
    try:
        lines = open(path).read().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise KittiFileError(path, f"unreadable label file ({type(err).__name__}: {err})") from err
    objects = [parse_label_line(line, path, n + 1) for n, line in enumerate(lines) if line.strip()]
    return [obj for obj in objects if obj["name"] not in IGNORED_NAMES]


def boxes_camera_to_lidar(objects, calib):
    """[K, 7] LiDAR boxes (x, y, z at the centre, dx = l, dy = w, dz = h, heading) of label objects."""
    if not objects:
        return np.zeros((0, 7), dtype=np.float32)
    location = np.array([obj["location"] for obj in objects], dtype=np.float64)
    l, w, h = (np.array([obj[k] for obj in objects], dtype=np.float64) for k in ("l", "w", "h"))
    centre = rect_to_lidar(location, calib)
    centre[:, 2] += h / 2
    heading = -(np.pi / 2 + np.array([obj["rotation_y"] for obj in objects], dtype=np.float64))
    return np.concatenate([centre, np.stack([l, w, h, heading], axis=1)], axis=1).astype(np.float32)


def points_in_boxes(xyz, boxes):
    """[K] int32: how many of the points lie inside each LiDAR box (x, y, z, dx, dy, dz, heading)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    counts = np.zeros(len(boxes), dtype=np.int32)
    for k, (x, y, z, dx, dy, dz, heading) in enumerate(np.asarray(boxes, dtype=np.float64)):
        d = xyz - (x, y, z)
        cos, sin = np.cos(heading), np.sin(heading)
        along, across = d[:, 0] * cos + d[:, 1] * sin, -d[:, 0] * sin + d[:, 1] * cos
        inside = (np.abs(along) <= dx / 2) & (np.abs(across) <= dy / 2) & (np.abs(d[:, 2]) <= dz / 2)
        counts[k] = int(inside.sum())
    return counts


def label_annos(objects, calib, xyz=None):
    """The Waymo-style `annos` of a frame (what the probe reads): name, gt_boxes_lidar [K, 7], num_points_in_gt
    [K] (counted in `xyz` when given, else absent), and the label's truncated, occluded, alpha, bbox."""
    boxes = boxes_camera_to_lidar(objects, calib)
    annos = {"name": np.array([obj["name"] for obj in objects], dtype=str),
             "gt_boxes_lidar": boxes,
             "truncated": np.array([obj["truncated"] for obj in objects], dtype=np.float32),
             "occluded": np.array([obj["occluded"] for obj in objects], dtype=np.int32),
             "alpha": np.array([obj["alpha"] for obj in objects], dtype=np.float32),
             "bbox": np.array([obj["bbox"] for obj in objects], dtype=np.float32).reshape(-1, 4)}
    if xyz is not None:
        annos["num_points_in_gt"] = points_in_boxes(xyz, boxes)
    return annos


def normalise_info_annos(annos):
    """OpenPCDet's info `annos` aligned as label_annos gives them: its `name` (and per-object arrays) also list
    the DontCare objects after the others, while `gt_boxes_lidar` holds only the others; keep those rows."""
    boxes = np.asarray(annos.get("gt_boxes_lidar", np.zeros((0, 7))), dtype=np.float32).reshape(-1, 7)
    count = len(boxes)
    out = {"gt_boxes_lidar": boxes}
    for key in ("name", "truncated", "occluded", "alpha", "bbox", "num_points_in_gt"):
        if key in annos:
            out[key] = np.asarray(annos[key])[:count]
    keep = ~np.isin(out.get("name", np.array([""] * count)), IGNORED_NAMES)
    return {key: value[keep] for key, value in out.items()}
