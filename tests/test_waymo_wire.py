"""A Waymo Frame encoded by hand, byte by byte, from the field numbers of the official message definitions
(waymo_open_dataset/dataset.proto and label.proto, proto2), without the package's message schema: the converter
parses it into the points and boxes the test frame of test_waymo_convert.py describes. A wrong field number in
the package's schema makes this frame parse into other fields, or none."""
import struct
import zlib

import numpy as np

from pcdet_bevmae.datasets.waymo_convert import frame_points, parse_frame
from pcdet_bevmae.datasets.waymo_convert.convert import frame_annos
from test_waymo_convert import (FRAME_POSE, FRONT_R1, LEFT_R1, LEFT_R2, TOP_INCLINATIONS, TOP_R1, TOP_R2,
                                expected_points, image, transform)

# dataset.proto
MATRIX_DATA, MATRIX_SHAPE, SHAPE_DIMS = 1, 2, 1                    # MatrixFloat.data (packed), .shape; dims
TRANSFORM = 1                                                      # Transform.transform (repeated double)
CAM_NAME, CAM_WIDTH, CAM_HEIGHT = 1, 4, 5                          # CameraCalibration
LASER_CAL_NAME, BEAM_INCLINATIONS, INCL_MIN, INCL_MAX, LASER_CAL_EXTRINSIC = 1, 2, 3, 4, 5
CONTEXT_NAME, CONTEXT_CAMERAS, CONTEXT_LASERS = 1, 2, 3            # Context
RI_COMPRESSED, RI_POSE_COMPRESSED = 2, 4                           # RangeImage
LASER_NAME, RI_RETURN1, RI_RETURN2 = 1, 2, 3                       # Laser
FRAME_CONTEXT, FRAME_TIMESTAMP, FRAME_POSE_FIELD, FRAME_LASERS, FRAME_LABELS = 1, 2, 3, 5, 6
# label.proto
LABEL_BOX, LABEL_METADATA, LABEL_TYPE, LABEL_ID = 1, 2, 3, 4
LABEL_DET_DIFF, LABEL_TRACK_DIFF, LABEL_NUM_POINTS = 5, 6, 7
BOX = {"center_x": 1, "center_y": 2, "center_z": 3, "width": 4, "length": 5, "height": 6, "heading": 7}
META = {"speed_x": 1, "speed_y": 2, "accel_x": 3, "accel_y": 4}

VARINT, FIXED64, LENGTH, FIXED32 = 0, 1, 2, 5


def varint(n):
    out = bytearray()
    n &= (1 << 64) - 1
    while True:
        low, n = n & 0x7F, n >> 7
        out.append(low | (0x80 if n else 0))
        if not n:
            return bytes(out)


def tag(number, wire):
    return varint(number << 3 | wire)


def v(number, n):
    return tag(number, VARINT) + varint(n)


def d(number, x):
    return tag(number, FIXED64) + struct.pack("<d", x)


def ld(number, payload):
    payload = payload.encode() if isinstance(payload, str) else payload
    return tag(number, LENGTH) + varint(len(payload)) + payload


def doubles(number, values):  # proto2 repeated double, not packed: one field per value
    return b"".join(d(number, float(x)) for x in values)


def matrix_float(array):
    array = np.asarray(array, np.float32)
    packed = b"".join(struct.pack("<f", x) for x in array.ravel())
    shape = b"".join(v(SHAPE_DIMS, n) for n in array.shape)
    return zlib.compress(ld(MATRIX_DATA, packed) + ld(MATRIX_SHAPE, shape))


def laser_calibration(name, extrinsic, inclinations=(), low=0.0, high=0.0):
    return (v(LASER_CAL_NAME, name) + doubles(BEAM_INCLINATIONS, inclinations) + d(INCL_MIN, low)
            + d(INCL_MAX, high) + ld(LASER_CAL_EXTRINSIC, doubles(TRANSFORM, extrinsic.ravel())))


def laser(name, r1, r2=None, pixel_pose=None):
    first = ld(RI_COMPRESSED, matrix_float(r1))
    if pixel_pose is not None:
        first += ld(RI_POSE_COMPRESSED, matrix_float(pixel_pose))
    out = v(LASER_NAME, name) + ld(RI_RETURN1, first)
    return out + (ld(RI_RETURN2, ld(RI_COMPRESSED, matrix_float(r2))) if r2 is not None else b"")


def label(kind, obj_id, speed):
    box = b"".join(d(BOX[k], x) for k, x in (("center_x", 10.0), ("center_y", -3.0), ("center_z", 1.0),
                                                ("length", 4.5), ("width", 2.0), ("height", 1.6), ("heading", 0.3)))
    meta = d(META["speed_x"], speed[0]) + d(META["speed_y"], speed[1]) + d(META["accel_x"], 0.5) \
        + d(META["accel_y"], 0.0)
    return (ld(LABEL_BOX, box) + ld(LABEL_METADATA, meta) + v(LABEL_TYPE, kind) + ld(LABEL_ID, obj_id)
            + v(LABEL_DET_DIFF, 1) + v(LABEL_TRACK_DIFF, 2) + v(LABEL_NUM_POINTS, 42))


def hand_encoded_frame():
    """test_waymo_convert.make_frame's frame, on the wire."""
    cameras = b"".join(ld(CONTEXT_CAMERAS, v(CAM_NAME, i + 1) + v(CAM_WIDTH, w) + v(CAM_HEIGHT, h))
                       for i, (h, w) in enumerate([(1280, 1920)] * 3 + [(886, 1920)] * 2))
    lasers = b"".join(ld(CONTEXT_LASERS, c) for c in (
        laser_calibration(3, transform(np.pi / 2, (2.0, 1.0, 1.0))),
        laser_calibration(1, transform(0.0, (0.0, 0.0, 2.0)), TOP_INCLINATIONS, -0.2, 0.2),
        laser_calibration(5, transform(np.pi, (-1.0, 0.0, 1.0)), low=-0.1, high=0.1),
        laser_calibration(2, transform(0.0, (4.0, 0.0, 1.0)), low=-0.1, high=0.1),
        laser_calibration(4, transform(-np.pi / 2, (2.0, -1.0, 1.0)), low=-0.1, high=0.1)))
    pose = np.zeros((3, 4, 6), np.float32)
    pose[..., 2] = FRAME_POSE[0]
    pose[..., 3:] = FRAME_POSE[1]
    pose[1, 1, 4] += 1.0
    pose[0, 2, 0] = np.pi / 2
    frame = ld(FRAME_CONTEXT, ld(CONTEXT_NAME, "ctx-a") + cameras + lasers)
    frame += v(FRAME_TIMESTAMP, 1_600_000_000_000_000)
    frame += ld(FRAME_POSE_FIELD, doubles(TRANSFORM, transform(*FRAME_POSE).ravel()))
    for entry in (laser(2, image(2, 4, FRONT_R1), image(2, 4, {})),
                  laser(1, image(3, 4, TOP_R1), image(3, 4, TOP_R2), pose),
                  laser(3, image(2, 4, LEFT_R1), image(2, 4, LEFT_R2)), laser(4, image(2, 4, {}))):
        frame += ld(FRAME_LASERS, entry)
    for kind, obj_id, speed in ((1, "car-1", (0.0, 10.0)), (0, "unknown-1", (0.0, 0.0)), (3, "sign-1", (0, 0))):
        frame += ld(FRAME_LABELS, label(kind, obj_id, speed))
    return frame


def test_a_hand_encoded_frame_converts_to_the_known_points_and_boxes():
    frame = parse_frame(hand_encoded_frame())
    assert frame.context.name == "ctx-a" and frame.timestamp_micros == 1_600_000_000_000_000
    assert [(c.width, c.height) for c in frame.context.camera_calibrations][3] == (1920, 886)
    points, counts = frame_points(frame)
    assert counts == [4, 1, 2, 0, 0]
    np.testing.assert_allclose(points, expected_points(), atol=2e-5)
    annos = frame_annos(frame, transform(*FRAME_POSE))
    assert list(annos["name"]) == ["Vehicle", "Sign"] and list(annos["obj_ids"]) == ["car-1", "sign-1"]
    # x, y, z, length (dx), width (dy), height, heading, then the speed in the vehicle frame
    np.testing.assert_allclose(annos["gt_boxes_lidar"][0], [10, -3, 1, 4.5, 2.0, 1.6, 0.3, 10, 0], atol=1e-5)
    assert list(annos["num_points_in_gt"]) == [42, 42] and list(annos["difficulty"]) == [1, 1]
