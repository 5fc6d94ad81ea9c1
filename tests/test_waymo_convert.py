"""Waymo tfrecords -> processed layout without TensorFlow: CRC-32C, record framing, the Frame messages, range
image geometry (explicit and uniform beam inclinations, extrinsics, the top lidar's per-pixel pose) on frames
written here with points whose positions are known, and the resumable, parallel conversion."""
import importlib.util
import pickle
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
from easydict import EasyDict

from pcdet_bevmae.datasets.waymo_convert import (convert_sequence, frame_points, message_classes, parse_frame,
                                                 read_records, write_records)
from pcdet_bevmae.records.crc32c import _crc32c_python, crc32c, masked_crc32c
from pcdet_bevmae.datasets.waymo_convert.range_image import parse_matrix_float, rotation_from_euler
from pcdet_bevmae.records.tfrecord import TFRecordError

REPO = Path(__file__).resolve().parents[1]
TAG = "waymo_processed_data_v0_5_0"
FRAME_POSE = (np.pi / 2, (100.0, 200.0, 0.0))  # yaw, translation: vehicle -> global


def load_create_infos():
    spec = importlib.util.spec_from_file_location("create_infos_tool", REPO / "tools" / "create_infos.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---------------------------------------------------------------------------------------------- framing

def test_crc32c_known_values_and_mask():
    # RFC 3720 B.4 and the usual check value
    assert crc32c(b"123456789") == 0xE3069283
    assert crc32c(bytes(32)) == 0x8A9136AA
    assert crc32c(b"\xff" * 32) == 0x62A8AB43
    assert crc32c(bytes(range(32))) == 0x46DD794E
    data = np.random.default_rng(0).integers(0, 256, 100_000, dtype=np.uint8).tobytes()
    assert crc32c(data) == _crc32c_python(data)  # compiled and plain paths agree
    crc = crc32c(b"123456789")
    assert masked_crc32c(b"123456789") == ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def test_records_round_trip_and_corruption_is_caught(tmp_path):
    path = tmp_path / "a.tfrecord"
    records = [b"", b"hello", bytes(range(256)) * 40]
    write_records(path, records)
    raw = path.read_bytes()
    assert len(raw) == sum(16 + len(r) for r in records)
    assert struct.unpack("<Q", raw[16:24])[0] == 5  # the second header (after 12 + 0 + 4 bytes): length 5
    assert list(read_records(path)) == records

    broken = bytearray(raw)
    broken[-10] ^= 0x01
    path.write_bytes(bytes(broken))
    with pytest.raises(TFRecordError, match="record 2: data checksum"):
        list(read_records(path))
    assert len(list(read_records(path, verify_crc=False))) == 3
    path.write_bytes(raw[:-3])
    with pytest.raises(TFRecordError, match="record 2: truncated"):
        list(read_records(path))
    path.write_bytes(b"not a tfrecord file at all")
    with pytest.raises(TFRecordError, match="record 0: length checksum"):
        list(read_records(path))


def test_matrix_float_from_the_wire():
    cls = message_classes()["MatrixFloat"]
    values = np.arange(24, dtype=np.float32).reshape(2, 3, 4) / 7
    m = cls()
    m.data.extend(values.ravel().tolist())
    m.shape.dims.extend([2, 3, 4])
    np.testing.assert_array_equal(parse_matrix_float(m.SerializeToString()), values)
    # unpacked floats and packed dims parse too (shape first)
    unpacked = b"\x12\x04\x0a\x02\x01\x02" + b"".join(b"\x0d" + struct.pack("<f", v) for v in (1.5, -2.0))
    np.testing.assert_array_equal(parse_matrix_float(unpacked), [[1.5, -2.0]])


def test_euler_convention():
    roll, pitch, yaw = 0.3, -0.2, 1.1

    def rx(a):
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    def ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    def rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(rotation_from_euler(roll, pitch, yaw), rz(yaw) @ ry(pitch) @ rx(roll), atol=1e-12)


# ---------------------------------------------------------------------------------------------- frames

def transform(yaw, t):
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = t
    return m


def compressed(array):
    m = message_classes()["MatrixFloat"]()
    m.data.extend(np.asarray(array, np.float32).ravel().tolist())
    m.shape.dims.extend(array.shape)
    return zlib.compress(m.SerializeToString())


def image(height, width, pixels):
    """[H, W, 4] range image, empty (range -1) but for pixels {(row, col): (range, intensity, elongation, nlz)}."""
    img = np.zeros((height, width, 4), np.float32)
    img[..., 0] = -1.0
    for (r, c), values in pixels.items():
        img[r, c] = values
    return img


# Top lidar: explicit inclinations, 3 x 4 pixels, mounted at (0, 0, 2). Column c looks along vehicle azimuth
# ((4 - c - 0.5) / 4 * 2 - 1) * pi: 0.75 pi, 0.25 pi, -0.25 pi, -0.75 pi. Row 0 is the highest beam.
TOP_INCLINATIONS = [-0.2, 0.0, 0.2]
TOP_R1 = {(1, 1): (5 * np.sqrt(2), 1, 0.1, -1), (0, 2): (10.0, 2, 0.2, -1), (2, 3): (4.0, 3, 0.3, 1)}
TOP_R2 = {(1, 1): (8 * np.sqrt(2), 4, 0.4, -1)}
# Front lidar: uniform inclinations over [-0.1, 0.1] (rows: 0.05, -0.05), at (4, 0, 1).
FRONT_R1 = {(1, 0): (2.0, 5, 0.5, -1)}
# Left lidar: turned 90 deg, at (2, 1, 1), all beams level (min = max = 0).
LEFT_R1 = {(0, 1): (3 * np.sqrt(2), 6, 0.6, -1)}
LEFT_R2 = {(1, 3): (np.sqrt(2), 7, 0.7, 1)}


def polar(r, incl, az, mount=(0.0, 0.0, 0.0)):
    return np.array([r * np.cos(az) * np.cos(incl), r * np.sin(az) * np.cos(incl), r * np.sin(incl)]) + mount


def expected_points():
    """Vehicle-frame xyz and the three channels, in the converter's order (lasers by name, first return then
    second, pixels row-major): by hand where no sine is involved, else by the formula."""
    top_02 = polar(10.0, 0.2, -0.25 * np.pi, (0, 0, 2))  # row 0 = the highest beam (0.2)
    rolled = [top_02[0], -top_02[2], top_02[1]]          # that pixel's pose is rolled 90 deg: Rx(90) p
    return np.array([
        [*rolled, 2, 0.2, -1],                                     # TOP r1 (0, 2)
        [6.0, 5.0, 2.0, 1, 0.1, -1],      # TOP r1 (1, 1): (5, 5, 2), the vehicle 1 m further along x at the pixel
        [*polar(4.0, -0.2, -0.75 * np.pi, (0, 0, 2)), 3, 0.3, 1],  # TOP r1 (2, 3), pixel pose = frame pose
        [9.0, 8.0, 2.0, 4, 0.4, -1],      # TOP r2 (1, 1): (8, 8, 2) and the same pixel pose
        [*polar(2.0, -0.05, 0.75 * np.pi, (4, 0, 1)), 5, 0.5, -1],  # FRONT r1 (1, 0): uniform rows 0.05, -0.05
        [5.0, 4.0, 1.0, 6, 0.6, -1],      # SIDE_LEFT r1 (0, 1): 3 m along x and y from (2, 1, 1)
        [1.0, 0.0, 1.0, 7, 0.7, 1],       # SIDE_LEFT r2 (1, 3): 1 m back and right (azimuth -0.75 pi)
    ])


def make_frame(timestamp=1_600_000_000_000_000, name="ctx-a", with_labels=True):
    cls = message_classes()
    frame = cls["Frame"]()
    frame.context.name = name
    frame.timestamp_micros = timestamp
    frame_pose = transform(FRAME_POSE[0], FRAME_POSE[1])
    frame.pose.transform.extend(frame_pose.ravel().tolist())
    for i, (h, w) in enumerate([(1280, 1920)] * 3 + [(886, 1920)] * 2):
        cam = frame.context.camera_calibrations.add()
        cam.name, cam.width, cam.height = i + 1, w, h

    def calibration(name, extrinsic, inclinations=None, low=0.0, high=0.0):
        c = frame.context.laser_calibrations.add()
        c.name = name
        c.extrinsic.transform.extend(extrinsic.ravel().tolist())
        if inclinations is not None:
            c.beam_inclinations.extend(inclinations)
        c.beam_inclination_min, c.beam_inclination_max = low, high
    # stored out of order: the converter sorts by laser name
    calibration(3, transform(np.pi / 2, (2.0, 1.0, 1.0)))
    calibration(1, transform(0.0, (0.0, 0.0, 2.0)), TOP_INCLINATIONS, -0.2, 0.2)
    calibration(5, transform(np.pi, (-1.0, 0.0, 1.0)), low=-0.1, high=0.1)
    calibration(2, transform(0.0, (4.0, 0.0, 1.0)), low=-0.1, high=0.1)
    calibration(4, transform(-np.pi / 2, (2.0, -1.0, 1.0)), low=-0.1, high=0.1)

    # top per-pixel poses: the frame pose, but pixel (1, 1) 1 m further along the vehicle's x (world +y) and
    # pixel (0, 2) rolled by 90 deg
    pose = np.zeros((3, 4, 6), np.float32)
    pose[..., 2] = FRAME_POSE[0]
    pose[..., 3:] = FRAME_POSE[1]
    pose[1, 1, 4] += 1.0
    pose[0, 2, 0] = np.pi / 2

    def laser(name, r1, r2, pixel_pose=None):
        entry = frame.lasers.add()
        entry.name = name
        entry.ri_return1.range_image_compressed = compressed(r1)
        if r2 is not None:
            entry.ri_return2.range_image_compressed = compressed(r2)
        if pixel_pose is not None:
            entry.ri_return1.range_image_pose_compressed = compressed(pixel_pose)
    laser(2, image(2, 4, FRONT_R1), image(2, 4, {}))
    laser(1, image(3, 4, TOP_R1), image(3, 4, TOP_R2), pose)
    laser(3, image(2, 4, LEFT_R1), image(2, 4, LEFT_R2))
    laser(4, image(2, 4, {}), None)  # REAR (5) has no laser entry at all

    if with_labels:
        for kind, obj_id, speed in ((1, "car-1", (0.0, 10.0)), (0, "unknown-1", (0.0, 0.0)), (3, "sign-1", (0, 0))):
            label = frame.laser_labels.add()
            label.type, label.id = kind, obj_id
            label.box.center_x, label.box.center_y, label.box.center_z = 10.0, -3.0, 1.0
            label.box.length, label.box.width, label.box.height, label.box.heading = 4.5, 2.0, 1.6, 0.3
            label.metadata.speed_x, label.metadata.speed_y = speed
            label.metadata.accel_x, label.metadata.accel_y = 0.5, 0.0
            label.detection_difficulty_level, label.tracking_difficulty_level = 1, 2
            label.num_lidar_points_in_box = 42
    return frame


def test_frame_points_land_where_the_geometry_says():
    frame = parse_frame(make_frame().SerializeToString())
    points, counts = frame_points(frame)
    assert points.dtype == np.float32 and points.shape == (7, 6)
    assert counts == [4, 1, 2, 0, 0]  # TOP, FRONT, SIDE_LEFT, SIDE_RIGHT, REAR
    np.testing.assert_allclose(points, expected_points(), atol=2e-5)


def write_raw(raw):
    (raw / "training").mkdir(parents=True)
    (raw / "validation").mkdir()
    a = [make_frame(1_600_000_000_000_000 + 100_000 * i).SerializeToString() for i in range(2)]
    write_records(raw / "training" / "segment-aaa_with_camera_labels.tfrecord", a)
    write_records(raw / "validation" / "segment-bbb_with_camera_labels.tfrecord",
                  [make_frame(name="ctx-b", with_labels=False).SerializeToString()])


def test_conversion_layout_resume_and_reader(tmp_path, tiny_cfg):
    from pcdet_bevmae.datasets import build_dataset
    from pcdet_bevmae.demo import write_waymo_processed

    raw, out = tmp_path / "raw", tmp_path / "waymo"
    write_raw(raw)
    tool = load_create_infos()
    assert tool.main(["waymo", "--raw", str(raw), "--out", str(out), "--workers", "2", "--quiet"]) == 0
    assert (out / "ImageSets" / "train.txt").read_text() == "segment-aaa_with_camera_labels.tfrecord\n"
    assert (out / "ImageSets" / "val.txt").read_text() == "segment-bbb_with_camera_labels.tfrecord\n"
    seq = out / TAG / "segment-aaa_with_camera_labels"
    assert sorted(p.name for p in seq.iterdir()) == ["0000.npy", "0001.npy", "segment-aaa_with_camera_labels.pkl"]
    np.testing.assert_allclose(np.load(seq / "0001.npy"), expected_points(), atol=2e-5)
    with open(seq / "segment-aaa_with_camera_labels.pkl", "rb") as f:
        infos = pickle.load(f)
    info = infos[1]
    assert info["frame_id"] == "segment-aaa_with_camera_labels_001"
    assert info["point_cloud"] == {"num_features": 5, "lidar_sequence": "segment-aaa_with_camera_labels",
                                   "sample_idx": 1}
    assert info["metadata"] == {"context_name": "ctx-a", "timestamp_micros": 1_600_000_000_100_000}
    assert info["image"]["image_shape_0"] == (1280, 1920) and info["image"]["image_shape_4"] == (886, 1920)
    np.testing.assert_allclose(info["pose"], transform(*FRAME_POSE), atol=1e-5)
    assert info["pose"].dtype == np.float32 and info["num_points_of_each_lidar"] == [4, 1, 2, 0, 0]
    annos = info["annos"]
    assert list(annos["name"]) == ["Vehicle", "Sign"] and list(annos["obj_ids"]) == ["car-1", "sign-1"]
    # global speed (0, 10) with the vehicle turned 90 deg: (10, 0) in the vehicle frame
    np.testing.assert_allclose(annos["gt_boxes_lidar"][0], [10, -3, 1, 4.5, 2.0, 1.6, 0.3, 10, 0], atol=1e-5)
    np.testing.assert_allclose(annos["speed_global"][0], [0, 10])
    assert list(annos["num_points_in_gt"]) == [42, 42] and list(annos["difficulty"]) == [1, 1]

    # the same layout as the demo writer's (the reference of OpenPCDet's processed Waymo infos)
    demo = tmp_path / "demo"
    write_waymo_processed(demo, 1, 1, seed=0, num_beams=8, azimuth_steps=64, progress=False)
    demo_seq = next((demo / TAG).iterdir())
    with open(demo_seq / f"{demo_seq.name}.pkl", "rb") as f:
        demo_info = pickle.load(f)[0]
    assert set(info) == set(demo_info)
    for key in ("point_cloud", "metadata", "image", "annos"):
        assert set(info[key]) == set(demo_info[key]), key
    for key, value in demo_info["annos"].items():
        assert annos[key].shape[1:] == value.shape[1:], key
    assert np.load(demo_seq / "0000.npy").shape[1] == np.load(seq / "0000.npy").shape[1] == 6
    with open(out / "waymo_infos_train.pkl", "rb") as f:
        assert [i["frame_id"] for i in pickle.load(f)] == [i["frame_id"] for i in infos]
    with open(out / "waymo_infos_val.pkl", "rb") as f:
        val = pickle.load(f)
    assert len(val) == 1 and len(val[0]["annos"]["name"]) == 0 and val[0]["annos"]["gt_boxes_lidar"].shape == (0, 9)

    # the reader takes it as is
    cfg = tiny_cfg(pcr=[-12.8, -12.8, -2.0, 12.8, 12.8, 4.0])
    cfg.DATA_CONFIG.DATA_PATH = str(out)
    cfg.DATA_CONFIG.SAMPLED_INTERVAL = EasyDict(train=1, test=1)
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    assert len(ds) == 2
    np.testing.assert_allclose(ds.get_sample(0)["points"][:, :3], expected_points()[:, :3], atol=2e-5)
    assert ds[(0, 1)]["bad_samples"] == []

    # resumable: finished sequences are skipped; a sequence without its pkl is done again
    mtimes = {p: p.stat().st_mtime_ns for p in seq.iterdir()}
    from pcdet_bevmae.datasets.waymo_convert import convert_tfrecords
    summary = convert_tfrecords(raw, out, workers=1, progress=False, log=None)
    assert (summary["converted"], summary["skipped"]) == (0, 2)
    assert {p: p.stat().st_mtime_ns for p in seq.iterdir()} == mtimes
    (out / TAG / "segment-bbb_with_camera_labels" / "segment-bbb_with_camera_labels.pkl").unlink()
    summary = convert_tfrecords(raw, out, workers=1, progress=False, log=None)
    assert (summary["converted"], summary["skipped"], summary["frames"]) == (1, 1, 1)
    assert (out / "ImageSets" / "val.txt").read_text() == "segment-bbb_with_camera_labels.tfrecord\n"


def test_a_bad_file_is_reported_and_the_others_converted(tmp_path):
    raw, out = tmp_path / "raw", tmp_path / "waymo"
    write_raw(raw)
    bad = raw / "training" / "segment-ccc.tfrecord"
    good = (raw / "training" / "segment-aaa_with_camera_labels.tfrecord").read_bytes()
    bad.write_bytes(good[:len(good) * 2 // 3])                               # truncated
    write_records(raw / "training" / "segment-ddd.tfrecord", [b"\x0a\x05garbage"])  # not a Frame
    tool = load_create_infos()
    assert tool.main(["waymo", "--raw", str(raw), "--out", str(out), "--workers", "1", "--quiet"]) == 1
    from pcdet_bevmae.datasets.waymo_convert import convert_tfrecords
    summary = convert_tfrecords(raw, out, workers=1, progress=False, log=None)
    assert sorted(f["sequence"] for f in summary["failed"]) == ["segment-ccc", "segment-ddd"]
    assert any("truncated" in f["error"] for f in summary["failed"])
    assert summary["skipped"] == 2
    assert "segment-ccc" not in (out / "ImageSets" / "train.txt").read_text()
    assert not (out / TAG / "segment-ccc" / "segment-ccc.pkl").exists()
    with pytest.raises(Exception, match="segment-ddd"):
        convert_sequence(raw / "training" / "segment-ddd.tfrecord", out / TAG)


def test_split_option_and_builder_loads_without_the_package(tmp_path):
    raw, out = tmp_path / "raw", tmp_path / "waymo"
    raw.mkdir()
    write_records(raw / "segment-eee.tfrecord", [make_frame().SerializeToString()])
    tool = load_create_infos()
    assert tool.main(["waymo", "--raw", str(raw / "segment-eee.tfrecord"), "--out", str(out), "--split", "val",
                      "--quiet"]) == 0
    assert (out / "ImageSets" / "val.txt").read_text() == "segment-eee.tfrecord\n"
    assert not (out / "ImageSets" / "train.txt").exists()
    # Where torch does not import (a builder-only environment), the tool converts as well.
    alone = tmp_path / "waymo_alone"
    script = ("import sys; sys.modules['torch'] = None; sys.path.insert(0, sys.argv[1]); import create_infos; "
              "code = create_infos.main(sys.argv[2:]); "
              "assert 'pcdet_bevmae.datasets' not in sys.modules and '_bevmae.records.tfrecord' in sys.modules; "
              "sys.exit(code)")
    proc = subprocess.run([sys.executable, "-c", script, str(REPO / "tools"), "waymo", "--raw",
                           str(raw / "segment-eee.tfrecord"), "--out", str(alone), "--split", "val", "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    written = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert sorted(str(p.relative_to(alone)) for p in alone.rglob("*") if p.is_file()) == written


def test_files_no_list_or_folder_places_are_refused_before_anything_is_written(tmp_path):
    """Without ImageSets (OpenPCDet's lists not copied) and without training/ validation/ folders, nothing says
    which segments are val: the tool stops, naming the missing lists and the fixes, and writes nothing."""
    raw, out = tmp_path / "raw_data", tmp_path / "waymo"
    raw.mkdir()
    for name in ("segment-aaa", "segment-bbb"):
        write_records(raw / f"{name}.tfrecord", [make_frame().SerializeToString()])
    tool = load_create_infos()
    with pytest.raises(SystemExit) as stop:
        tool.main(["waymo", "--raw", str(raw), "--out", str(out), "--workers", "1", "--quiet"])
    message = str(stop.value.code)
    assert message.startswith("create_infos waymo: cannot tell train from val for 2 of 2 tfrecords "
                              "(segment-aaa.tfrecord, segment-bbb.tfrecord): ")
    assert f"{out / 'ImageSets'} has no train.txt or val.txt" in message
    assert "cp ../OpenPCDet/data/waymo/ImageSets/train.txt ../OpenPCDet/data/waymo/ImageSets/val.txt" in message
    assert "--unlisted train" in message
    assert not out.exists()  # refused before any conversion

    # the lists copied (val.txt names bbb; train.txt names aaa): each goes where its list says
    (out / "ImageSets").mkdir(parents=True)
    (out / "ImageSets" / "val.txt").write_text("segment-bbb.tfrecord\n")
    with pytest.raises(SystemExit, match=r"for 1 of 2 tfrecords \(segment-aaa.tfrecord\): .* has no train.txt,"):
        tool.main(["waymo", "--raw", str(raw), "--out", str(out), "--workers", "1", "--quiet"])
    (out / "ImageSets" / "train.txt").write_text("segment-aaa.tfrecord\n")
    assert tool.main(["waymo", "--raw", str(raw), "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert (out / "ImageSets" / "val.txt").read_text() == "segment-bbb.tfrecord\n"
    assert (out / "ImageSets" / "train.txt").read_text() == "segment-aaa.tfrecord\n"

    # a file the lists do not name, placed on purpose with --unlisted; the listed ones keep their splits
    write_records(raw / "segment-ccc.tfrecord", [make_frame().SerializeToString()])
    with pytest.raises(SystemExit, match=r"1 of 3 tfrecords \(segment-ccc.tfrecord\): .*train.txt and val.txt do "
                                         "not list them"):
        tool.main(["waymo", "--raw", str(raw), "--out", str(out), "--workers", "1", "--quiet"])
    assert tool.main(["waymo", "--raw", str(raw), "--out", str(out), "--workers", "1", "--quiet",
                      "--unlisted", "train"]) == 0
    assert (out / "ImageSets" / "train.txt").read_text() == "segment-aaa.tfrecord\nsegment-ccc.tfrecord\n"
    assert (out / "ImageSets" / "val.txt").read_text() == "segment-bbb.tfrecord\n"
