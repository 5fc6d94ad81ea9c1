"""Waymo range images -> points in the vehicle frame (numpy only).

Geometry (the dataset's documented conventions):
- row r has inclination incl[H - 1 - r] of the laser's ascending beam inclinations: the explicit
  `beam_inclinations` when given, else H values spread uniformly over [min, max] at bin centres
  (min + (i + 0.5) / H * (max - min)); row 0 is the highest beam;
- column c has azimuth ((W - c - 0.5) / W * 2 - 1) * pi - atan2(E[1, 0], E[0, 0]) in the sensor frame, E being
  the laser's extrinsic (sensor -> vehicle), so that column azimuths are even in the vehicle frame;
- a pixel with range r > 0 is the sensor-frame point r * (cos az cos incl, sin az cos incl, sin incl), taken to
  the vehicle frame by E;
- for the top lidar, each pixel also has its own vehicle pose [roll, pitch, yaw, x, y, z] (vehicle -> global at
  the time the pixel was captured, R = Rz(yaw) Ry(pitch) Rx(roll)): the point goes to the global frame with it
  and back into the frame's vehicle frame with the inverse of the frame pose.
Range image channels: range, intensity, elongation, is-in-no-label-zone.
"""
import zlib

import numpy as np

from ...records.wire import WireError, read_varint


class RangeImageError(ValueError):
    pass


def _varint(buf, pos):
    try:
        return read_varint(buf, pos)
    except WireError:
        raise RangeImageError("truncated varint in MatrixFloat") from None


def _skip(buf, pos, wire_type):
    if wire_type == 0:
        return _varint(buf, pos)[1]
    if wire_type == 1:
        return pos + 8
    if wire_type == 2:
        length, pos = _varint(buf, pos)
        return pos + length
    if wire_type == 5:
        return pos + 4
    raise RangeImageError(f"unsupported wire type {wire_type} in MatrixFloat")


def _parse_shape(buf):
    dims, pos = [], 0
    while pos < len(buf):
        tag, pos = _varint(buf, pos)
        field, wire_type = tag >> 3, tag & 7
        if field == 1 and wire_type == 0:
            value, pos = _varint(buf, pos)
            dims.append(value)
        elif field == 1 and wire_type == 2:  # packed
            length, pos = _varint(buf, pos)
            end = pos + length
            while pos < end:
                value, pos = _varint(buf, pos)
                dims.append(value)
        else:
            pos = _skip(buf, pos, wire_type)
    return [d - (1 << 64) if d >= 1 << 63 else d for d in dims]


def parse_matrix_float(buf):
    """A serialized MatrixFloat (field 1: float data, packed; field 2: MatrixShape dims) as a float32 array of
    its shape. Read straight from the wire: a protobuf repeated float field is far slower to turn into numpy."""
    chunks, dims, pos = [], None, 0
    while pos < len(buf):
        tag, pos = _varint(buf, pos)
        field, wire_type = tag >> 3, tag & 7
        if field == 1 and wire_type == 2:
            length, pos = _varint(buf, pos)
            if length % 4 or pos + length > len(buf):
                raise RangeImageError("MatrixFloat data of a bad length")
            chunks.append(np.frombuffer(buf, dtype="<f4", count=length // 4, offset=pos))
            pos += length
        elif field == 1 and wire_type == 5:  # unpacked float
            chunks.append(np.frombuffer(buf, dtype="<f4", count=1, offset=pos))
            pos += 4
        elif field == 2 and wire_type == 2:
            length, pos = _varint(buf, pos)
            dims = _parse_shape(buf[pos:pos + length])
            pos += length
        else:
            pos = _skip(buf, pos, wire_type)
    data = np.concatenate(chunks).astype(np.float32) if chunks else np.zeros(0, np.float32)
    if dims is None:
        raise RangeImageError("MatrixFloat without a shape")
    if int(np.prod(dims)) != data.size:
        raise RangeImageError(f"MatrixFloat shape {dims} does not match its {data.size} values")
    return data.reshape(dims)


def decompress_matrix(compressed):
    try:
        return parse_matrix_float(zlib.decompress(compressed))
    except zlib.error as err:
        raise RangeImageError(f"range image does not decompress: {err}") from err


def decode_range_image(range_image_msg, channels=4):
    """[H, W, channels] float32 of a RangeImage message (compressed or the deprecated plain form), or None when
    the return is empty."""
    if range_image_msg.range_image_compressed:
        image = decompress_matrix(range_image_msg.range_image_compressed)
    elif range_image_msg.HasField("range_image") and len(range_image_msg.range_image.data):
        m = range_image_msg.range_image
        image = np.asarray(m.data, dtype=np.float32).reshape(list(m.shape.dims))
    else:
        return None
    if image.ndim != 3 or image.shape[2] < channels:
        raise RangeImageError(f"range image of shape {image.shape}, expected [H, W, {channels}]")
    return image


def transform_from_proto(transform, name="transform"):
    values = np.asarray(transform.transform, dtype=np.float64)
    if values.size != 16:
        raise RangeImageError(f"{name} has {values.size} values, expected a 4x4 matrix")
    return values.reshape(4, 4)


def row_inclinations(calibration, height):
    """Inclination of each range-image row (row 0 = the highest beam)."""
    explicit = np.asarray(calibration.beam_inclinations, dtype=np.float64)
    if explicit.size:
        if explicit.size != height:
            raise RangeImageError(f"laser {calibration.name}: {explicit.size} beam inclinations for {height} rows")
        ascending = explicit
    else:
        low, high = calibration.beam_inclination_min, calibration.beam_inclination_max
        ascending = low + (np.arange(height) + 0.5) / height * (high - low)
    return ascending[::-1]


def column_azimuths(extrinsic, width):
    """Sensor-frame azimuth of each range-image column."""
    correction = np.arctan2(extrinsic[1, 0], extrinsic[0, 0])
    ratios = (np.arange(width, 0, -1) - 0.5) / width
    return (ratios * 2.0 - 1.0) * np.pi - correction


def rotation_from_euler(roll, pitch, yaw):
    """[..., 3, 3] rotations Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rot = np.empty(np.shape(roll) + (3, 3))
    rot[..., 0, 0] = cy * cp
    rot[..., 0, 1] = cy * sp * sr - sy * cr
    rot[..., 0, 2] = cy * sp * cr + sy * sr
    rot[..., 1, 0] = sy * cp
    rot[..., 1, 1] = sy * sp * sr + cy * cr
    rot[..., 1, 2] = sy * sp * cr - cy * sr
    rot[..., 2, 0] = -sp
    rot[..., 2, 1] = cp * sr
    rot[..., 2, 2] = cp * cr
    return rot


def range_image_to_points(image, extrinsic, inclinations, pixel_pose=None, frame_pose=None):
    """Points of the valid pixels (range > 0), row-major: xyz [N, 3] float64 in the vehicle frame and the other
    channels [N, C - 1] (intensity, elongation, NLZ flag)."""
    height, width = image.shape[:2]
    rows, cols = np.nonzero(image[..., 0] > 0)
    ranges = image[rows, cols, 0].astype(np.float64)
    incl = np.asarray(inclinations, dtype=np.float64)[rows]
    azimuth = column_azimuths(extrinsic, width)[cols]
    cos_incl = np.cos(incl)
    xyz = np.stack([ranges * np.cos(azimuth) * cos_incl, ranges * np.sin(azimuth) * cos_incl,
                    ranges * np.sin(incl)], axis=1)
    xyz = xyz @ extrinsic[:3, :3].T + extrinsic[:3, 3]
    if pixel_pose is not None:
        if pixel_pose.shape[:2] != (height, width):
            raise RangeImageError(f"pixel pose of shape {pixel_pose.shape} for a {height}x{width} range image")
        if frame_pose is None:
            raise RangeImageError("a pixel pose needs the frame pose")
        pose = pixel_pose[rows, cols].astype(np.float64)
        rot = rotation_from_euler(pose[:, 0], pose[:, 1], pose[:, 2])
        world = np.einsum("nij,nj->ni", rot, xyz) + pose[:, 3:6]
        vehicle_from_world = np.linalg.inv(frame_pose)
        xyz = world @ vehicle_from_world[:3, :3].T + vehicle_from_world[:3, 3]
    return xyz, image[rows, cols, 1:]
