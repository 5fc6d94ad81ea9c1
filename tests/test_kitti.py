"""KITTI (OpenPCDet's data/kitti layout) for the VoxelNet family: split lists and folders, training + testing
scans, camera 2's field of view, bad files naming themselves, label_2 lines as LiDAR boxes, OpenPCDet's infos,
the probe's reading of the labels, KITTI raw drives as a folder, the shipped configs, and the real frames in
../shared/data/kitti when they are there.

The tiny tree is written by hand: its calib files use round numbers, so every expected pixel, box and count
below is worked out in the comments."""
import os
import pickle
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import logger_with_lines
from pcdet_bevmae.config import cfg_from_yaml_file
from pcdet_bevmae.datasets import build_dataset
from pcdet_bevmae.datasets.dataset import BadSampleError
from pcdet_bevmae.datasets.kitti_calib import fov_mask, read_calib
from pcdet_bevmae.schema import load_config, validate_config

REPO = Path(__file__).resolve().parents[1]
CFG = "cfgs/kitti/bevmae_second.yaml"
REAL = REPO.parent / "shared" / "data" / "kitti"
OPC_TOOLS = Path(os.environ.get("OPENPCDET_SRC", REPO.parent / "shared" / "third_party" / "OpenPCDet")) / "tools"

# Tr_velo_to_cam maps LiDAR (x fwd, y left, z up) to camera (x right, y down, z fwd) with an offset:
#   cam = (-y, -z - 0.1, x - 0.2).   P2: f = 700, centre (600, 180), no baseline, so u = 700 * cam_x / cam_z + 600.
TR = "0 -1 0 0 0 0 -1 -0.1 1 0 0 -0.2"
P2 = "700 0 600 0 0 700 180 0 0 0 1 0"
R0_PLAIN = "1 0 0 0 1 0 0 0 1"
# A rotation about the camera x axis with cos 0.8, sin 0.6 (rect = R0 cam): rows (1,0,0), (0,.8,-.6), (0,.6,.8).
R0_TILTED = "1 0 0 0 0.8 -0.6 0 0.6 0.8"

# Frame training/000000 (plain R0, image_2 PNG of 1000 x 300). For x = 10.2 the depth cam_z is 10:
#   A (10.2, 0, -0.1):  u = 600, v = 180                   inside
#   B (10.2, -5, -0.1): u = 700*5/10 + 600 = 950           inside (< 1000)
#   C (10.2, -6, -0.1): u = 1020                           outside (>= 1000; inside a 1242-wide image)
#   D (10.2, 2, -0.1):  u = -140 + 600 = 460               inside
#   E (10.2, 9, -0.1):  u = -630 + 600 = -30               outside (left)
#   F (10.2, 0, -2.1):  v = 700*2.0/10 + 180 = 320         outside (>= 300)
#   G (10.2, 0, -1.6):  v = 700*1.5/10 + 180 = 285         inside
#   H (-10.2, 0, -0.1): depth -10.4 (u, v = 600, 180)      outside: behind the camera
FOV_POINTS = [(10.2, 0, -0.1), (10.2, -5, -0.1), (10.2, -6, -0.1), (10.2, 2, -0.1), (10.2, 9, -0.1),
              (10.2, 0, -2.1), (10.2, 0, -1.6), (-10.2, 0, -0.1)]
FOV_KEPT = [0, 1, 3, 6]  # A, B, D, G
# Frame testing/000000 (plain R0, no image: IMAGE_SHAPE 375 x 1242):
#   P (10.2, -6, -0.1):   u = 1020 inside;   Q (10.2, -9.3, -0.1): u = 700*9.3/10 + 600 = 1251 outside
#   R (10.2, 0, -2.6):    v = 355 inside;    S (10.2, 0, -3.1):    v = 700*3.0/10 + 180 = 390 outside
TESTING_POINTS = [(10.2, -6, -0.1), (10.2, -9.3, -0.1), (10.2, 0, -2.6), (10.2, 0, -3.1)]
TESTING_KEPT = [0, 2]

# Frame training/000001 (tilted R0): one Car, h 1.5, w 1.6, l 4.0, bottom centre (2, 1, 10) in rect, ry 0.5.
#   cam = R0^T rect = (2, 0.8*1 + 0.6*10, -0.6*1 + 0.8*10) = (2, 6.8, 7.4)
#   LiDAR: x = cam_z + 0.2 = 7.6, y = -cam_x = -2.0, z = -cam_y - 0.1 = -6.9; centre z = -6.9 + 1.5/2 = -6.15
#   box = (7.6, -2.0, -6.15, dx = l = 4.0, dy = w = 1.6, dz = h = 1.5, heading = -(pi/2 + 0.5))
CAR_LINE = "Car 0.00 0 -1.57 100.00 120.00 200.00 220.00 1.50 1.60 4.00 2.00 1.00 10.00 0.50"
DONTCARE_LINE = "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10"
CAR_BOX = np.array([7.6, -2.0, -6.15, 4.0, 1.6, 1.5, -(np.pi / 2 + 0.5)])
# Points around that box: along its length a = (cos h, sin h), across it b = (-sin h, cos h). Half sizes 2, 0.8,
# 0.75: centre, +1.5 a, +0.7 b inside; +2.5 a, +0.9 b, +0.95 up outside -> 3 points in the box.
_A = np.array([np.cos(CAR_BOX[6]), np.sin(CAR_BOX[6]), 0.0])
_B = np.array([-np.sin(CAR_BOX[6]), np.cos(CAR_BOX[6]), 0.0])
BOX_POINTS = [CAR_BOX[:3], CAR_BOX[:3] + 1.5 * _A, CAR_BOX[:3] + 0.7 * _B, CAR_BOX[:3] + 2.5 * _A,
              CAR_BOX[:3] + 0.9 * _B, CAR_BOX[:3] + (0, 0, 0.95)]
# Frame training/000000's Car: bottom centre (0, 1.6, 10) in rect (plain R0) -> LiDAR (10.2, 0, -1.7), centre z
# -0.95, heading -(pi/2 + 0) : of the FOV points only G (10.2, 0, -1.6) is within 0.75 of z = -0.95 -> 1 point.
CAR0_LINE = "Car 0.00 0 0.00 500.00 150.00 700.00 250.00 1.50 1.60 4.00 0.00 1.60 10.00 0.00"


def calib_text(r0):
    zeros = " ".join(["0"] * 12)
    return (f"P0: {zeros}\nP1: {zeros}\nP2: {P2}\nP3: {zeros}\nR0_rect: {r0}\nTr_velo_to_cam: {TR}\n"
            f"Tr_imu_to_velo: {zeros}\n")


def png_bytes(width, height):
    """A valid 8-bit grey PNG of width x height."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    rows = b"".join(b"\x00" + b"\x00" * width for _ in range(height))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def write_scan(path, xyz):
    """x, y, z and intensity = 0.1 * (row + 1), so each point is known by its intensity."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    intensity = (0.1 * np.arange(1, len(xyz) + 1, dtype=np.float32))[:, None]
    path.parent.mkdir(parents=True, exist_ok=True)
    np.concatenate([xyz, intensity], axis=1).astype(np.float32).tofile(path)


def write_tree(root):
    for folder, idx, points, r0, label in (("training", "000000", FOV_POINTS, R0_PLAIN, [CAR0_LINE, DONTCARE_LINE]),
                                           ("training", "000001", BOX_POINTS, R0_TILTED, [CAR_LINE, DONTCARE_LINE]),
                                           ("testing", "000000", TESTING_POINTS, R0_PLAIN, None)):
        write_scan(root / folder / "velodyne" / f"{idx}.bin", points)
        (root / folder / "calib").mkdir(parents=True, exist_ok=True)
        (root / folder / "calib" / f"{idx}.txt").write_text(calib_text(r0))
        if label is not None:
            (root / folder / "label_2").mkdir(parents=True, exist_ok=True)
            (root / folder / "label_2" / f"{idx}.txt").write_text("\n".join(label) + "\n")
    (root / "training" / "image_2").mkdir()
    (root / "training" / "image_2" / "000000.png").write_bytes(png_bytes(1000, 300))
    (root / "ImageSets").mkdir()
    for split, ids in (("train", "000000"), ("val", "000001"), ("test", "000000")):
        (root / "ImageSets" / f"{split}.txt").write_text(ids + "\n")
    return root


@pytest.fixture
def tree(tmp_path):
    return write_tree(tmp_path / "kitti")


def kitti(root, *sets, training=False, logger=None):
    cfg = load_config(REPO / CFG, ["DATA_CONFIG.DATA_PATH", str(root), *sets])
    return build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=training, logger=logger)


def intensities(points):
    return np.round(points[:, 3] * 10).astype(int).tolist()


# ---------------------------------------------------------------------------------------------- frames


def test_split_lists_name_their_frames_and_folders(tree):
    train, val = kitti(tree, training=True), kitti(tree)
    assert [i["frame_id"] for i in train.infos] == ["000000"] and [i["frame_id"] for i in val.infos] == ["000001"]
    test = kitti(tree, "DATA_CONFIG.DATA_SPLIT.test", "test")
    assert [(i["split_dir"], i["frame_id"]) for i in test.infos] == [("testing", "testing_000000")]
    # the testing scan, not training's 000000: its 4 points, read without the crop
    plain = kitti(tree, "DATA_CONFIG.DATA_SPLIT.test", "test", "DATA_CONFIG.FOV_POINTS_ONLY", "False")
    assert intensities(plain.get_sample(0)["points"]) == [1, 2, 3, 4]
    assert plain.get_sample(0)["points"][1, :3] == pytest.approx([10.2, -9.3, -0.1])
    with pytest.raises(FileNotFoundError, match=r"ImageSets/trainval\.txt.*training,testing"):
        kitti(tree, "DATA_CONFIG.DATA_SPLIT.test", "trainval")


def test_training_and_testing_scans_pretrain_together_without_split_lists(tree):
    for path in (tree / "ImageSets").iterdir():
        path.unlink()
    (tree / "ImageSets").rmdir()
    data = kitti(tree, "DATA_CONFIG.DATA_SPLIT.train", "training,testing", "DATA_CONFIG.FOV_POINTS_ONLY", "False",
                 training=True)
    assert [(i["split_dir"], i["point_cloud"]["lidar_idx"]) for i in data.infos] == [
        ("training", "000000"), ("training", "000001"), ("testing", "000000")]
    assert [len(data.get_sample(k)["points"]) for k in range(3)] == [8, 6, 4]
    batch = data[2]  # a whole training sample: augmented, voxelized, masked
    assert batch["frame_id"] == "testing_000000" and len(batch["voxel_coords"]) > 0 and batch["bad_samples"] == []
    with pytest.raises(FileNotFoundError, match=r"ImageSets/train\.txt"):
        kitti(tree, training=True)


def test_a_feature_the_velodyne_files_lack_is_named(tree):
    sets = ("DATA_CONFIG.POINT_FEATURE_ENCODING.src_feature_list", "x,y,z,intensity,elongation",
            "DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list", "x,y,z,elongation")
    with pytest.raises(ValueError, match=r"src_feature_list: \['elongation'\] are not KITTI features.*'intensity'\]"):
        kitti(tree, *sets)


def test_field_of_view_keeps_the_points_inside_camera_2s_image(tree):
    logger, lines = logger_with_lines("fov")
    data = kitti(tree, "DATA_CONFIG.DATA_SPLIT.test", "train,test", logger=logger)
    assert intensities(data.get_sample(0)["points"]) == [k + 1 for k in FOV_KEPT]       # the PNG's 1000 x 300
    assert intensities(data.get_sample(1)["points"]) == [k + 1 for k in TESTING_KEPT]   # IMAGE_SHAPE 375 x 1242
    assert data.default_shape_frames == 1 and any("IMAGE_SHAPE [375, 1242]" in line for line in lines)
    # without the PNG, the 1242 x 375 default keeps C (u = 1020 < 1242) and F (v = 320 < 375) as well
    (tree / "training" / "image_2" / "000000.png").unlink()
    assert intensities(kitti(tree, "DATA_CONFIG.DATA_SPLIT.test", "train").get_sample(0)["points"]) == \
        [1, 2, 3, 4, 6, 7]


def test_field_of_view_divides_by_the_rect_depth_as_openpcdet():
    # P2 with a translation in its last row: w = cam_z + 0.5, depth d = w - 0.5 = cam_z = 10 for x = 10.2.
    # u = (700 * cam_x + 600 * cam_z + 45) / d. cam_x = 9.2214: 12500 / 10 = 1250 outside (over w: 1190.5, inside);
    # cam_x = 8: 11645 / 10 = 1164.5 inside.
    calib = {"P2": np.array([[700, 0, 600, 45], [0, 700, 180, 0], [0, 0, 1, 0.5]], dtype=float),
             "R0_rect": np.eye(3), "Tr_velo_to_cam": np.array([[0, -1, 0, 0], [0, 0, -1, -0.1], [1, 0, 0, -0.2]])}
    assert fov_mask(np.array([[10.2, -9.2214, -0.1], [10.2, -8.0, -0.1]]), calib, (375, 1242)).tolist() == \
        [False, True]


# ---------------------------------------------------------------------------------------------- bad files


@pytest.mark.parametrize("content,why", [
    (b"\x00" * (16 * 3 + 2), "50 bytes is not a whole number of KITTI points"),    # truncated mid-float
    (b"\x00" * 20, "20 bytes is not a whole number of KITTI points"),              # 5 floats: a wrong size
    (b"", "no points"),
])
def test_a_bad_scan_names_the_file_and_is_replaced(tree, content, why):
    bad = tree / "testing" / "velodyne" / "000000.bin"
    bad.write_bytes(content)
    data = kitti(tree, "DATA_CONFIG.DATA_SPLIT.test", "train,test")
    with pytest.raises(BadSampleError, match=why) as err:
        data.get_sample(1)
    assert err.value.path == str(bad)
    sample = data[1]  # replaced by a good frame, the bad one reported
    assert sample["frame_id"] == "000000" and sample["bad_samples"]
    assert all(line.startswith(f"{bad}: ") for line in sample["bad_samples"])


def test_bad_calib_label_info_and_missing_scans_name_the_file(tree):
    calib = tree / "training" / "calib" / "000000.txt"
    calib.write_text(calib_text(R0_PLAIN).replace("R0_rect:", "R0:"))
    with pytest.raises(BadSampleError, match="no 'R0_rect:' line") as err:
        kitti(tree, "DATA_CONFIG.DATA_SPLIT.test", "train").get_sample(0)
    assert err.value.path == str(calib)

    label = tree / "training" / "label_2" / "000001.txt"
    label.write_text(CAR_LINE + "\nCar 0.00 0 1.0 2.0\n")
    with pytest.raises(ValueError, match=f"{label}: line 2: 5 fields"):
        kitti(tree, "DATA_CONFIG.READ_LABELS", "True")

    (tree / "kitti_infos_val.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="kitti_infos_val.pkl: unreadable info file"):
        kitti(tree)
    (tree / "kitti_infos_val.pkl").unlink()

    (tree / "ImageSets" / "train.txt").write_text("000000\n000007\n")
    logger, lines = logger_with_lines("missing")
    data = kitti(tree, "DATA_CONFIG.DATA_SPLIT.test", "train", logger=logger)
    assert [i["frame_id"] for i in data.infos] == ["000000"]
    assert any("1 of 2 listed KITTI frames have no scan" in line and "000007.bin" in line for line in lines)


# ---------------------------------------------------------------------------------------------- labels


def test_a_label_line_becomes_the_lidar_box_computed_by_hand(tree):
    data = kitti(tree, "DATA_CONFIG.READ_LABELS", "True", "DATA_CONFIG.FOV_POINTS_ONLY", "False")
    annos = data.infos[0]["annos"]  # val = training/000001; its DontCare line is dropped
    assert annos["name"].tolist() == ["Car"]
    np.testing.assert_allclose(annos["gt_boxes_lidar"], [CAR_BOX], atol=1e-5)
    assert annos["num_points_in_gt"].tolist() == [3]
    assert annos["bbox"].tolist() == [[100, 120, 200, 220]] and annos["occluded"].tolist() == [0]

    first = kitti(tree, "DATA_CONFIG.READ_LABELS", "True", "DATA_CONFIG.DATA_SPLIT.test", "train").infos[0]["annos"]
    np.testing.assert_allclose(first["gt_boxes_lidar"], [[10.2, 0.0, -0.95, 4.0, 1.6, 1.5, -np.pi / 2]], atol=1e-5)
    assert first["num_points_in_gt"].tolist() == [1]  # G, counted among the FOV points
    with pytest.raises(FileNotFoundError, match="label_2"):  # testing/ has no labels
        kitti(tree, "DATA_CONFIG.READ_LABELS", "True", "DATA_CONFIG.DATA_SPLIT.test", "test")


def test_openpcdets_infos_give_the_frames_image_sizes_and_aligned_labels(tree):
    info = {"point_cloud": {"num_features": 4, "lidar_idx": "000001"},  # ImageSets/train.txt says 000000
            "image": {"image_idx": "000001", "image_shape": np.array([300, 1000])},
            "annos": {"name": np.array(["Car", "DontCare"]), "gt_boxes_lidar": np.array([[1, 2, 3, 4, 5, 6, 0.1]]),
                      "num_points_in_gt": np.array([7, -1]), "truncated": np.array([0.0, -1.0])}}
    with open(tree / "kitti_infos_train.pkl", "wb") as f:
        pickle.dump([info], f)
    data = kitti(tree, "DATA_CONFIG.DATA_SPLIT.test", "train", "DATA_CONFIG.INFO_PATH.test", "kitti_infos_train.pkl")
    assert [i["frame_id"] for i in data.infos] == ["000001"]
    annos = data.infos[0]["annos"]
    assert annos["name"].tolist() == ["Car"] and annos["num_points_in_gt"].tolist() == [7]
    assert annos["gt_boxes_lidar"].tolist() == [pytest.approx([1, 2, 3, 4, 5, 6, 0.1])]
    assert data.image_shape(data.infos[0]) == (300, 1000)
    # several split names read the split lists, not the infos
    both = kitti(tree, "DATA_CONFIG.DATA_SPLIT.test", "train,val", "DATA_CONFIG.INFO_PATH.test", "kitti_infos_train.pkl")
    assert [i["frame_id"] for i in both.infos] == ["000000", "000001"]


def test_the_probe_reads_the_labels_through_its_waymo_style_annos_branch(tree):
    from pcdet_bevmae.probe.features import FrameSet, frame_boxes, probe_data_config

    cfg = load_config(REPO / CFG, ["DATA_CONFIG.DATA_PATH", str(tree), "DATA_CONFIG.READ_LABELS", "True",
                                   "DATA_CONFIG.FOV_POINTS_ONLY", "False"])
    data = build_dataset(probe_data_config(cfg.DATA_CONFIG), cfg.CLASS_NAMES, training=False)
    boxes, labels = frame_boxes(FrameSet(data, [0], "waymo"), 0, cfg.CLASS_NAMES, min_points=1)
    np.testing.assert_allclose(boxes, [CAR_BOX], atol=1e-5)
    assert labels.tolist() == [0]  # Car
    assert frame_boxes(FrameSet(data, [0], "waymo"), 0, cfg.CLASS_NAMES, min_points=4)[0].shape == (0, 7)


# ---------------------------------------------------------------------------------------------- raw drives


def test_a_kitti_raw_drive_reads_as_a_folder_of_scans(tmp_path):
    drive = tmp_path / "raw" / "2011_09_26" / "2011_09_26_drive_0001_sync" / "velodyne_points" / "data"
    real = REAL / "velodyne" / "000000.bin"
    drive.mkdir(parents=True)
    if real.is_file():
        (drive / "0000000000.bin").write_bytes(real.read_bytes())
    else:
        write_scan(drive / "0000000000.bin", FOV_POINTS)
    (drive.parent / "timestamps.txt").write_text("2011-09-26 13:02:25.964389445\n")
    expected = np.fromfile(drive / "0000000000.bin", dtype=np.float32).reshape(-1, 4)
    data = kitti(tmp_path / "raw", "DATA_CONFIG.DATASET", "FolderDataset", training=True)
    assert len(data) == 1 and data.columns == ["x", "y", "z", "intensity"]
    np.testing.assert_array_equal(data.get_sample(0)["points"], expected)
    assert len(data[0]["voxel_coords"]) > 0
    (drive / "0000000001.bin").write_bytes(b"\x00" * 18)  # a scan cut off mid-float: 4.5 floats
    data = kitti(tmp_path / "raw", "DATA_CONFIG.DATASET", "FolderDataset", training=True)
    with pytest.raises(BadSampleError, match="0000000001.bin: 18 bytes is not a whole number of float32 values"):
        data.get_sample(1)


# ---------------------------------------------------------------------------------------------- configs


def test_the_shipped_config_has_the_voxelnet_familys_geometry():
    cfg = validate_config(cfg_from_yaml_file(REPO / CFG))
    data = cfg.DATA_CONFIG
    steps = {s.NAME: s for s in data.DATA_PROCESSOR}
    assert data.DATASET == "KittiDataset" and data.FOV_POINTS_ONLY is True
    assert data.POINT_CLOUD_RANGE == pytest.approx([0, -40, -3, 70.4, 40, 1])
    assert data.POINT_FEATURE_ENCODING.used_feature_list == ["x", "y", "z", "intensity"]
    assert steps["transform_points_to_voxels"].VOXEL_SIZE == pytest.approx([0.05, 0.05, 0.1])
    # 70.4 / 0.05 = 1408, 80 / 0.05 = 1600, 4 / 0.1 = 40; BEV cells 8 x 0.05 = 0.4 m -> 176 x 200
    assert steps["bev_mae_masking"].CELL_SIZE == pytest.approx([0.4, 0.4])
    assert "gt_sampling" in data.DATA_AUGMENTOR.DISABLE_AUG_LIST
    assert [a.ALONG_AXIS_LIST for a in data.DATA_AUGMENTOR.AUG_CONFIG_LIST if a.NAME == "random_world_flip"] == [["x"]]
    assert cfg.MODEL.BACKBONE_3D.NAME == "VoxelBackBone8x" and cfg.MODEL.MAP_TO_BEV.NUM_BEV_FEATURES == 256
    raw = yaml.safe_load((REPO / CFG).read_text())
    assert "_BASE_CONFIG_" not in raw and "_BASE_CONFIG_" not in yaml.safe_load(
        (REPO / raw["DATA_CONFIG"]["_BASE_CONFIG_"]).read_text())
    voxelnet = validate_config(cfg_from_yaml_file(REPO / "cfgs/waymo/bevmae_pretrain_voxelnet.yaml"))
    assert cfg.MODEL == voxelnet.MODEL and cfg.OPTIMIZATION == voxelnet.OPTIMIZATION


@pytest.mark.skipif(not (OPC_TOOLS / "cfgs" / "kitti_models").is_dir(), reason="no OpenPCDet source tree")
@pytest.mark.parametrize("name", ["second", "pv_rcnn", "voxel_rcnn_car", "second_iou"])
def test_one_config_serves_the_four_stock_kitti_detectors(name):
    """Read as YAML from OpenPCDet's own tree: each detector's encoder sections and dataset equal ours."""
    det = yaml.safe_load((OPC_TOOLS / "cfgs" / "kitti_models" / f"{name}.yaml").read_text())
    assert det["DATA_CONFIG"]["_BASE_CONFIG_"] == "cfgs/dataset_configs/kitti_dataset.yaml"
    assert not {"POINT_CLOUD_RANGE", "DATA_PROCESSOR", "POINT_FEATURE_ENCODING"} & set(det["DATA_CONFIG"])
    theirs = yaml.safe_load((OPC_TOOLS / "cfgs" / "dataset_configs" / "kitti_dataset.yaml").read_text())
    ours = cfg_from_yaml_file(REPO / CFG)
    assert theirs["POINT_CLOUD_RANGE"] == pytest.approx(ours.DATA_CONFIG.POINT_CLOUD_RANGE)
    assert theirs["POINT_FEATURE_ENCODING"] == dict(ours.DATA_CONFIG.POINT_FEATURE_ENCODING)
    assert theirs["FOV_POINTS_ONLY"] is ours.DATA_CONFIG.FOV_POINTS_ONLY is True
    voxelize = [s for s in theirs["DATA_PROCESSOR"] if s["NAME"] == "transform_points_to_voxels"][0]
    assert voxelize["VOXEL_SIZE"] == [0.05, 0.05, 0.1]
    assert det["MODEL"]["VFE"] == {"NAME": "MeanVFE"} and det["MODEL"]["BACKBONE_3D"] == {"NAME": "VoxelBackBone8x"}
    assert det["MODEL"]["MAP_TO_BEV"] == dict(ours.MODEL.MAP_TO_BEV)


# ---------------------------------------------------------------------------------------------- real frames

# What OpenPCDet's own calibration code keeps of each scan with a 375 x 1242 image (run once on these files).
REAL_FOV_POINTS = {"000000": 20781, "000001": 18619, "000002": 20192}


@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data/kitti is not here")
def test_the_real_kitti_frames():
    data = kitti(REAL, "DATA_CONFIG.DATA_SPLIT.test", ".", "DATA_CONFIG.READ_LABELS", "True")
    assert [i["frame_id"] for i in data.infos] == ["000000", "000001", "000002"]
    plain = kitti(REAL, "DATA_CONFIG.DATA_SPLIT.test", ".", "DATA_CONFIG.FOV_POINTS_ONLY", "False")
    for k, info in enumerate(plain.infos):
        path = REAL / "velodyne" / f"{info['frame_id']}.bin"
        assert len(plain.get_sample(k)["points"]) == path.stat().st_size // 16 > 100000
        assert len(data.get_sample(k)["points"]) == REAL_FOV_POINTS[info["frame_id"]]
    cars = np.concatenate([i["annos"]["num_points_in_gt"][i["annos"]["name"] == "Car"] for i in data.infos])
    assert len(cars) >= 2 and (cars > 0).mean() >= 0.75
    # 000000's Pedestrian: h 1.89, w 0.48, l 1.20 at rect (1.84, 1.47, 8.41), ry 0.01; the centre by hand from the
    # calib file: rect -> cam with R0_rect^-1, cam -> LiDAR with Tr_velo_to_cam^-1, then z + 1.89 / 2
    calib = read_calib(REAL / "calib" / "000000.txt")
    tr = np.vstack([calib["Tr_velo_to_cam"], [0, 0, 0, 1]])
    cam = np.linalg.solve(calib["R0_rect"], [1.84, 1.47, 8.41])
    centre = np.linalg.solve(tr, np.append(cam, 1))[:3] + (0, 0, 1.89 / 2)
    box = data.infos[0]["annos"]["gt_boxes_lidar"][0]
    np.testing.assert_allclose(box, [*centre, 1.20, 0.48, 1.89, -(np.pi / 2 + 0.01)], atol=1e-5)
    assert box[:3] == pytest.approx([8.73, -1.86, -0.65], abs=0.01)  # 8.4 m ahead, 1.9 m to the right
    assert data.infos[0]["annos"]["num_points_in_gt"][0] > 100
    assert len(data[0]["voxel_coords"]) > 10000


def test_the_probe_opens_the_train_and_val_splits_with_their_boxes(tree):
    """The probe's own entry (open_frames): train split 000000 (its Car, hand-computed above: centre (10.2, 0,
    -0.95), 4 x 1.6 x 1.5, heading -pi/2), val split 000001 (CAR_BOX)."""
    from pcdet_bevmae.probe.features import frame_boxes, open_frames, probe_data_config

    cfg = load_config(REPO / CFG, ["DATA_CONFIG.DATA_PATH", str(tree), "DATA_CONFIG.FOV_POINTS_ONLY", "False"])
    train, val = open_frames(probe_data_config(cfg.DATA_CONFIG))
    assert [train.frame_id(0), val.frame_id(0)] == ["000000", "000001"]
    np.testing.assert_allclose(frame_boxes(train, 0, cfg.CLASS_NAMES)[0],
                               [[10.2, 0.0, -0.95, 4.0, 1.6, 1.5, -np.pi / 2]], atol=1e-5)
    np.testing.assert_allclose(frame_boxes(val, 0, cfg.CLASS_NAMES)[0], [CAR_BOX], atol=1e-5)
