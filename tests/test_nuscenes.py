"""nuScenes: the sweep-merging reader on hand-written infos, and the devkit-based info builder on a tiny dataset in
the nuScenes format written here (tables + .pcd.bin files); a hand-checked point lands where its transform says.

The scene (times in s after T0, poses as yaw about z and a translation):
- lidar mounted at (1, 0, 2) in the car, turned 90 deg (lidar x = car y);
- key frame L3 (t = 0.15) with the car at (10, 20, 0), yaw 0; sweeps L2 (t = 0.10, car at (9, 20, 0)),
  L1 (t = 0.05, car at (8, 20, 0)), L0 (t = 0, an earlier key frame, car at (7, 20, 0) turned 90 deg).
A point 3 m along the lidar's x in sweep L1 is at car (1, 3, 2), global (9, 23, 2), key car (-1, 3, 2), key lidar
(3, 2, 0); the same point in L0 is at car (1, 3, 2), global (4, 21, 2), key car (-6, 1, 2), key lidar (1, 7, 0).
"""
import importlib.util
import json
import logging
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from easydict import EasyDict

from pcdet_bevmae.config import cfg_from_list, cfg_from_yaml_file
from pcdet_bevmae.datasets import build_dataset
from pcdet_bevmae.datasets.nuscenes import choose_sweeps, remove_ego_points
from pcdet_bevmae.processor.sample_rng import STREAM_SWEEPS, SampleContext

REPO = Path(__file__).resolve().parents[1]
VERSION = "v1.0-mini"
T0 = 1_533_151_603_000_000  # microseconds
LIDAR_MOUNT = ((1.0, 0.0, 2.0), 90.0)
# sample_data name -> (time offset s, car translation, car yaw deg, is key frame)
LIDAR_FRAMES = {"L0": (0.00, (7, 20, 0), 90.0, True), "L1": (0.05, (8, 20, 0), 0.0, False),
                "L2": (0.10, (9, 20, 0), 0.0, False), "L3": (0.15, (10, 20, 0), 0.0, True)}
P = (3.0, 0.0, 0.0)
IN_KEY_FRAME = {"L1": (3.0, 2.0, 0.0), "L0": (1.0, 7.0, 0.0)}  # P of each sweep, by hand (module docstring)
EGO = (0.5, -0.5, 0.3)  # inside the 1 m ego square


def quat(yaw_deg):
    half = np.deg2rad(yaw_deg) / 2
    return [float(np.cos(half)), 0.0, 0.0, float(np.sin(half))]


def pose(yaw_deg, t):
    c, s = np.cos(np.deg2rad(yaw_deg)), np.sin(np.deg2rad(yaw_deg))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = t
    return m


def scan_of(name):
    """float32 [N, 5] x, y, z, intensity, ring of a lidar sample_data; intensity tells the frames apart."""
    base = {"L0": 40.0, "L1": 10.0, "L2": 20.0, "L3": 30.0}[name]
    rows = [(*P, base, 1), (*EGO, base + 1, 2), (20.0, -4.0, -1.5, base + 2, 3)]
    return np.array(rows, dtype=np.float32)


def lidar_file(name):
    folder = "samples" if LIDAR_FRAMES[name][3] else "sweeps"
    return f"{folder}/LIDAR_TOP/n000-2018-08-01__LIDAR_TOP__{T0 + int(LIDAR_FRAMES[name][0] * 1e6)}.pcd.bin"


# ---------------------------------------------------------------------------------------------- hand infos

def hand_infos(root, with_history=True):
    """OpenPCDet-style infos of the scene, transforms composed by hand, and the scans on disk."""
    data_root = root / VERSION
    for name in LIDAR_FRAMES:
        path = data_root / lidar_file(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        scan_of(name).tofile(path)
    mount = pose(LIDAR_MOUNT[1], LIDAR_MOUNT[0])
    ref_t, ref_xyz, ref_yaw, _ = LIDAR_FRAMES["L3"]
    ref_from_car, car_from_global = np.linalg.inv(mount), np.linalg.inv(pose(ref_yaw, ref_xyz))

    def sweep(name):
        t, xyz, yaw, _ = LIDAR_FRAMES[name]
        return {"lidar_path": lidar_file(name), "sample_data_token": name,
                "transform_matrix": ref_from_car @ car_from_global @ pose(yaw, xyz) @ mount,
                "time_lag": ref_t - t}
    sweeps = [sweep("L2"), sweep("L1"), sweep("L0")]
    sweeps += [sweeps[-1]] * 6
    first = {"lidar_path": lidar_file("L0"), "sample_data_token": "L0", "transform_matrix": None, "time_lag": 0}
    infos = [
        {"lidar_path": lidar_file("L0"), "token": "s0", "sweeps": [first] * 9, "timestamp": 0.0},
        {"lidar_path": lidar_file("L3"), "token": "s1", "sweeps": sweeps if with_history else [], "timestamp": 0.15},
    ]
    with open(data_root / "nuscenes_infos_10sweeps_train.pkl", "wb") as f:
        pickle.dump(infos, f)
    with open(data_root / "nuscenes_infos_10sweeps_val.pkl", "wb") as f:
        pickle.dump(infos[1:], f)
    return infos


def nuscenes_cfg(root, max_sweeps=10, pcr=(-30.0, -30.0, -5.0, 30.0, 30.0, 3.0), augment=False):
    cfg = cfg_from_yaml_file(REPO / "cfgs" / "nuscenes" / "bevmae_transfusion_lidar.yaml")
    data = cfg.DATA_CONFIG
    data.DATA_PATH, data.VERSION, data.MAX_SWEEPS = str(root), VERSION, max_sweeps
    data.POINT_CLOUD_RANGE = list(pcr)
    if not augment:
        data.DATA_AUGMENTOR.AUG_CONFIG_LIST = []
    for step in data.DATA_PROCESSOR:
        if step.NAME == "shuffle_points":
            step.SHUFFLE_ENABLED = EasyDict(train=False, test=False)
    return cfg


def load_create_infos():
    spec = importlib.util.spec_from_file_location("create_infos_tool", REPO / "tools" / "create_infos.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def rows_with_intensity(points, value):
    return points[np.isclose(points[:, 3], value)]


def test_sweeps_merge_into_the_key_frame_as_the_transforms_say(tmp_path):
    hand_infos(tmp_path)
    cfg = nuscenes_cfg(tmp_path)
    assert cfg.DATA_CONFIG.DATASET == "NuScenesDataset"
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    assert len(ds) == 2 and ds.point_feature_encoder.num_point_features == 5
    sample = ds.get_sample(1)
    points = sample["points"]
    assert points.dtype == np.float32 and points.shape[1] == 5
    assert sample["frame_id"] == Path(lidar_file("L3")).stem and sample["metadata"] == {"token": "s1"}

    key = rows_with_intensity(points, 30.0)  # the key frame: as stored, time 0, its ego point kept
    np.testing.assert_array_equal(key[:, :3], scan_of("L3")[:1, :3])
    np.testing.assert_array_equal(rows_with_intensity(points, 31.0)[:, :3], np.float32([EGO]))
    assert (points[:len(scan_of("L3")), 4] == 0).all()

    l1 = rows_with_intensity(points, 10.0)
    np.testing.assert_allclose(l1[:, :3], [IN_KEY_FRAME["L1"]], atol=1e-5)
    np.testing.assert_allclose(l1[:, 4], 0.10, atol=1e-6)
    l0 = rows_with_intensity(points, 40.0)  # L0 is listed 7 times (the earliest sweep repeated), like OpenPCDet
    assert len(l0) == 7
    np.testing.assert_allclose(l0[:, :3], np.tile(IN_KEY_FRAME["L0"], (7, 1)), atol=1e-5)
    np.testing.assert_allclose(l0[:, 4], 0.15, atol=1e-6)
    # ego points of the sweeps are gone, the far ones are kept
    for base in (11.0, 21.0, 41.0):
        assert len(rows_with_intensity(points, base)) == 0
    assert len(rows_with_intensity(points, 22.0)) == 1 and len(rows_with_intensity(points, 42.0)) == 7
    assert len(points) == 3 + 2 * 2 + 7 * 2

    # the first frame: 9 copies of itself, untransformed (transform_matrix None), time 0
    first = ds.get_sample(0)["points"]
    assert len(first) == 3 + 9 * 2
    np.testing.assert_array_equal(rows_with_intensity(first, 40.0)[:, :3], np.tile(P, (10, 1)))
    assert (first[:, 4] == 0).all()


def test_drop_repeated_sweeps(tmp_path):
    hand_infos(tmp_path)
    cfg = nuscenes_cfg(tmp_path)
    cfg.DATA_CONFIG.DROP_REPEATED_SWEEPS = True
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    first, second = ds.get_sample(0)["points"], ds.get_sample(1)["points"]
    np.testing.assert_array_equal(first, np.concatenate([scan_of("L0")[:, :4], np.zeros((3, 1), np.float32)], 1))
    assert len(second) == 3 + 3 * 2 and len(rows_with_intensity(second, 40.0)) == 1  # L2, L1, L0 once each
    np.testing.assert_allclose(rows_with_intensity(second, 40.0)[:, :3], [IN_KEY_FRAME["L0"]], atol=1e-5)


def test_max_sweeps_takes_a_seeded_random_subset(tmp_path):
    hand_infos(tmp_path)
    ds = build_dataset(nuscenes_cfg(tmp_path, max_sweeps=3).DATA_CONFIG, ["car"], training=True)
    one = ds.get_sample(1)["points"]
    assert len(one) == 3 + 2 * 2
    assert set(np.unique(one[:, 4]).astype(np.float64).round(3).tolist()) <= {0.0, 0.05, 0.1, 0.15}

    ds.seed = 7
    draws = []
    for epoch in range(12):
        context = SampleContext(ds.seed, epoch, 1)
        a, b = ds.get_sample(1, context)["points"], ds.get_sample(1, context)["points"]
        np.testing.assert_array_equal(a, b)  # same (seed, epoch, index): same sweeps
        draws.append(tuple(sorted(np.unique(a[:, 4]).round(3))))
    assert len(set(draws)) > 1  # another epoch, another subset
    rng = np.random.default_rng([7, 3, 1, STREAM_SWEEPS])
    assert choose_sweeps(9, 3, rng).tolist() == sorted(np.random.default_rng([7, 3, 1, STREAM_SWEEPS])
                                                       .choice(9, 2, replace=False).tolist())
    assert choose_sweeps(9, 10, None).tolist() == list(range(9)) and choose_sweeps(3, 10, None).tolist() == [0, 1, 2]

    # through __getitem__ with (epoch, index) keys: repeatable
    ds1 = build_dataset(nuscenes_cfg(tmp_path, max_sweeps=2).DATA_CONFIG, ["car"], training=True)
    np.testing.assert_array_equal(ds1[(4, 1)]["points"], ds1[(4, 1)]["points"])
    single = build_dataset(nuscenes_cfg(tmp_path, max_sweeps=1).DATA_CONFIG, ["car"], training=True).get_sample(1)
    np.testing.assert_array_equal(single["points"][:, :4], scan_of("L3")[:, :4])


def test_missing_sweep_files_are_skipped_and_counted(tmp_path, caplog):
    hand_infos(tmp_path)
    (tmp_path / VERSION / lidar_file("L1")).unlink()
    logger = logging.getLogger("test_nuscenes")
    with caplog.at_level(logging.WARNING, logger="test_nuscenes"):
        ds = build_dataset(nuscenes_cfg(tmp_path).DATA_CONFIG, ["car"], training=True, logger=logger)
        assert "1 of 3 sweep files" in caplog.text
        points = ds.get_sample(1)["points"]
    assert len(rows_with_intensity(points, 10.0)) == 0 and len(rows_with_intensity(points, 20.0)) == 1
    assert ds.missing_sweeps == 1
    assert "1 sweep file(s) missing so far" in caplog.text
    for _ in range(9):
        ds.get_sample(1)
    assert ds.missing_sweeps == 10 and "10 sweep file(s) missing so far" in caplog.text
    assert "2 sweep file(s)" not in caplog.text  # warned at 1, 10, 100, ... only

    # a missing key frame is a bad sample: replaced, and reported
    (tmp_path / VERSION / lidar_file("L3")).unlink()
    item = ds[(0, 1)]
    assert item["frame_id"] == Path(lidar_file("L0")).stem
    assert "file" in item["bad_samples"][0] or "No such" in item["bad_samples"][0]


def test_through_the_pipeline_and_feature_selection(tmp_path):
    hand_infos(tmp_path)
    cfg = nuscenes_cfg(tmp_path, pcr=(-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), augment=True)
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    item = ds[(0, 1)]
    assert item["voxels"].shape[2] == 5 and item["bad_samples"] == []
    assert list(ds.grid_size) == [1440, 1440, 40] and ds.voxel_size == [0.075, 0.075, 0.2]
    # eval mode reads the val infos
    val = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=False)
    assert len(val) == 1 and val.data_augmentor is None

    cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list = ["x", "y", "z", "timestamp"]
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    assert ds.point_feature_encoder.num_point_features == 4
    cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list = ["x", "y", "z", "timestamp"]
    cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.src_feature_list = ["x", "y", "z", "ring", "timestamp"]
    with pytest.raises(ValueError, match=r"\['ring'\] are not nuScenes features.*'intensity', 'timestamp'\]"):
        build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)


def test_missing_infos_say_how_to_build_them(tmp_path):
    (tmp_path / VERSION).mkdir()
    with pytest.raises(FileNotFoundError, match="create_infos.py nuscenes"):
        build_dataset(nuscenes_cfg(tmp_path).DATA_CONFIG, ["car"], training=True)


def test_remove_ego_points_is_strict():
    pts = np.array([[0.99, -0.99, 0], [1.0, 0, 0], [0, -1.0, 0], [2, 0.5, 0]], np.float32)
    np.testing.assert_array_equal(remove_ego_points(pts), pts[1:])


# ---------------------------------------------------------------------------------------------- devkit tables

def token(*parts):
    return "-".join(str(p) for p in parts)


def write_nuscenes_tables(root, names=("scene-0061", "scene-0103")):
    """A v1.0-mini-named dataset: scene-0061 (mini_train) is the scene of the module docstring with a CAM_FRONT
    image per sample and three boxes; scene-0103 (mini_val) has one key frame and no camera. `names` renames the
    two scenes. Returns the dataroot."""
    data_root = root / VERSION
    tables = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor",
                                    "calibrated_sensor", "ego_pose", "log", "scene", "sample", "sample_data",
                                    "sample_annotation", "map")}
    tables["sensor"] = [{"token": "sensor-lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
                        {"token": "sensor-cam", "channel": "CAM_FRONT", "modality": "camera"}]
    tables["calibrated_sensor"] = [
        {"token": "cs-lidar", "sensor_token": "sensor-lidar", "translation": list(LIDAR_MOUNT[0]),
         "rotation": quat(LIDAR_MOUNT[1]), "camera_intrinsic": []},
        {"token": "cs-cam", "sensor_token": "sensor-cam", "translation": [1.5, 0.0, 1.5],
         "rotation": [0.5, -0.5, 0.5, -0.5], "camera_intrinsic": [[1000, 0, 800], [0, 1000, 450], [0, 0, 1]]}]
    tables["category"] = [{"token": "cat-car", "name": "vehicle.car", "description": ""},
                          {"token": "cat-animal", "name": "animal", "description": ""}]
    tables["log"] = [{"token": "log0", "logfile": "n000", "vehicle": "n000", "date_captured": "2018-08-01",
                      "location": "singapore-onenorth"}]
    (data_root / "maps").mkdir(parents=True)
    (data_root / "maps" / "placeholder.png").write_bytes(b"")  # the devkit only checks that it exists
    tables["map"] = [{"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior",
                      "filename": "maps/placeholder.png"}]

    def sample_data(tok, sample_tok, t, xyz, yaw, key, filename, cs, prev, nxt, fmt="pcd"):
        tables["ego_pose"].append({"token": tok, "timestamp": t, "rotation": quat(yaw), "translation": list(xyz)})
        tables["sample_data"].append({"token": tok, "sample_token": sample_tok, "ego_pose_token": tok,
                                      "calibrated_sensor_token": cs, "timestamp": t, "fileformat": fmt,
                                      "is_key_frame": key, "height": 0 if fmt == "pcd" else 900,
                                      "width": 0 if fmt == "pcd" else 1600, "filename": filename,
                                      "prev": prev, "next": nxt})

    # scene-0061: samples s0 (L0) and s1 (L3)
    order = list(LIDAR_FRAMES)
    for i, name in enumerate(order):
        t, xyz, yaw, key = LIDAR_FRAMES[name]
        sample_tok = {"L0": "s0", "L3": "s1"}.get(name, "s1")
        sample_data(name, sample_tok, T0 + int(t * 1e6), xyz, yaw, key, lidar_file(name), "cs-lidar",
                    order[i - 1] if i else "", order[i + 1] if i + 1 < len(order) else "")
        (data_root / lidar_file(name)).parent.mkdir(parents=True, exist_ok=True)
        scan_of(name).tofile(data_root / lidar_file(name))
    for sample_tok, name in (("s0", "L0"), ("s1", "L3")):
        t, xyz, yaw, _ = LIDAR_FRAMES[name]
        sample_data(f"cam-{sample_tok}", sample_tok, T0 + int(t * 1e6) + 10, xyz, yaw, True,
                    f"samples/CAM_FRONT/{sample_tok}.jpg", "cs-cam", "cam-s0" if sample_tok == "s1" else "",
                    "cam-s1" if sample_tok == "s0" else "", fmt="jpg")
    tables["sample"] += [
        {"token": "s0", "timestamp": T0, "prev": "", "next": "s1", "scene_token": "scene-a"},
        {"token": "s1", "timestamp": T0 + 150_000, "prev": "s0", "next": "", "scene_token": "scene-a"}]
    tables["scene"].append({"token": "scene-a", "log_token": "log0", "nbr_samples": 2, "first_sample_token": "s0",
                            "last_sample_token": "s1", "name": names[0], "description": ""})

    # scene-0103: one key frame, no camera, no history
    sample_data("M0", "m0", T0 + 5_000_000, (50, 50, 0), 0.0, True,
                "samples/LIDAR_TOP/n000-2018-08-01__LIDAR_TOP__m0.pcd.bin", "cs-lidar", "", "")
    scan_of("L2").tofile(data_root / "samples/LIDAR_TOP/n000-2018-08-01__LIDAR_TOP__m0.pcd.bin")
    tables["sample"].append({"token": "m0", "timestamp": T0 + 5_000_000, "prev": "", "next": "",
                             "scene_token": "scene-b"})
    tables["scene"].append({"token": "scene-b", "log_token": "log0", "nbr_samples": 1, "first_sample_token": "m0",
                            "last_sample_token": "m0", "name": names[1], "description": ""})

    # boxes: a car seen in s0 and s1 (moving +x at 10 m/s in the world), one with no points, an animal
    def annotation(tok, sample_tok, inst, xyz, yaw, lidar_pts, radar_pts, prev="", nxt=""):
        tables["sample_annotation"].append({
            "token": tok, "sample_token": sample_tok, "instance_token": inst, "visibility_token": "",
            "attribute_tokens": [], "translation": list(xyz), "size": [2.0, 4.0, 1.5], "rotation": quat(yaw),
            "prev": prev, "next": nxt, "num_lidar_pts": lidar_pts, "num_radar_pts": radar_pts})
    annotation("a-car-0", "s0", "i-car", (10.5, 23.0, 1.0), 0.0, 12, 0, nxt="a-car-1")
    annotation("a-car-1", "s1", "i-car", (12.0, 23.0, 1.0), 0.0, 5, 1, prev="a-car-0")
    annotation("a-empty", "s1", "i-empty", (30.0, 20.0, 1.0), 0.0, 0, 0)
    annotation("a-dog", "s1", "i-dog", (11.0, 18.0, 0.3), 45.0, 3, 0)
    tables["instance"] = [
        {"token": "i-car", "category_token": "cat-car", "nbr_annotations": 2, "first_annotation_token": "a-car-0",
         "last_annotation_token": "a-car-1"},
        {"token": "i-empty", "category_token": "cat-car", "nbr_annotations": 1,
         "first_annotation_token": "a-empty", "last_annotation_token": "a-empty"},
        {"token": "i-dog", "category_token": "cat-animal", "nbr_annotations": 1, "first_annotation_token": "a-dog",
         "last_annotation_token": "a-dog"}]

    (data_root / VERSION).mkdir(parents=True)
    for name, records in tables.items():
        (data_root / VERSION / f"{name}.json").write_text(json.dumps(records))
    return data_root


def test_devkit_builder_writes_infos_the_reader_merges(tmp_path):
    pytest.importorskip("nuscenes", reason="nuscenes-devkit not installed (pip install .[nuscenes])")
    create_infos = load_create_infos()
    data_root = write_nuscenes_tables(tmp_path)
    assert create_infos.main(["nuscenes", "--root", str(tmp_path), "--version", VERSION, "--quiet"]) == 0
    with open(data_root / "nuscenes_infos_10sweeps_train.pkl", "rb") as f:
        train = pickle.load(f)
    with open(data_root / "nuscenes_infos_10sweeps_val.pkl", "rb") as f:
        val = pickle.load(f)
    assert [i["token"] for i in train] == ["s0", "s1"] and [i["token"] for i in val] == ["m0"]

    s0, s1 = train
    assert s1["lidar_path"] == lidar_file("L3") and s1["cam_front_path"] == "samples/CAM_FRONT/s1.jpg"
    np.testing.assert_allclose(s1["cam_intrinsic"], [[1000, 0, 800], [0, 1000, 450], [0, 0, 1]])
    assert s1["timestamp"] == pytest.approx((T0 + 150_000) * 1e-6)
    assert len(s1["sweeps"]) == 9
    assert [s["sample_data_token"] for s in s1["sweeps"]] == ["L2", "L1"] + ["L0"] * 7
    assert [s["time_lag"] for s in s1["sweeps"][:3]] == pytest.approx([0.05, 0.10, 0.15], abs=1e-6)
    # the transform takes sweep L1's point P to (3, 2, 0) in the key frame (by hand, module docstring)
    for name in ("L1", "L0"):
        tm = next(s for s in s1["sweeps"] if s["sample_data_token"] == name)["transform_matrix"]
        np.testing.assert_allclose(tm @ [*P, 1.0], [*IN_KEY_FRAME[name], 1.0], atol=1e-9)
    np.testing.assert_allclose(s1["ref_from_car"] @ [1.0, 3.0, 2.0, 1.0], [3.0, 0.0, 0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(s1["car_from_global"] @ [11.0, 20.0, 0.0, 1.0], [1.0, 0.0, 0.0, 1.0], atol=1e-9)
    # the first frame of a scene: 9 copies of itself, no transform
    assert [s["transform_matrix"] for s in s0["sweeps"]] == [None] * 9
    assert {s["lidar_path"] for s in s0["sweeps"]} == {s0["lidar_path"]}
    assert val[0]["cam_front_path"] is None and val[0]["cam_intrinsic"] is None

    # boxes in the key frame's lidar frame: the car at global (12, 23, 1) is at lidar (3, -1, -1), heading -90 deg,
    # moving (0, -10) m/s; the box with no points is left out; the animal maps to 'ignore'
    assert list(s1["gt_names"]) == ["car", "ignore"] and list(s1["gt_boxes_token"]) == ["a-car-1", "a-dog"]
    np.testing.assert_allclose(s1["gt_boxes"][0], [3, -1, -1, 4, 2, 1.5, -np.pi / 2, 0, -10], atol=1e-4)
    assert s1["gt_boxes"].shape == (2, 9) and list(s1["num_lidar_pts"]) == [5, 3]
    assert list(s1["num_radar_pts"]) == [1, 0]

    # the reader merges the built infos exactly as the hand-made ones
    cfg = nuscenes_cfg(tmp_path)
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    points = ds.get_sample(1)["points"]
    np.testing.assert_allclose(rows_with_intensity(points, 10.0)[:, :3], [IN_KEY_FRAME["L1"]], atol=1e-5)
    np.testing.assert_allclose(rows_with_intensity(points, 40.0)[:, :3], np.tile(IN_KEY_FRAME["L0"], (7, 1)),
                               atol=1e-5)
    hand = hand_infos(tmp_path / "hand")
    hand_ds = build_dataset(nuscenes_cfg(tmp_path / "hand").DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    np.testing.assert_allclose(points, hand_ds.get_sample(1)["points"], atol=1e-5)
    assert hand[1]["token"] == "s1"

    # a nuScenes download used as is (tables in ROOT/VERSION) builds the same infos, in ROOT
    before = (data_root / "nuscenes_infos_10sweeps_train.pkl").read_bytes()
    assert create_infos.main(["nuscenes", "--root", str(data_root), "--version", VERSION, "--quiet"]) == 0
    assert (data_root / "nuscenes_infos_10sweeps_train.pkl").read_bytes() == before

    # one sweep per info (the shared mini scene has no sweep files)
    assert create_infos.main(["nuscenes", "--root", str(tmp_path), "--version", VERSION, "--max_sweeps", "1",
                              "--quiet"]) == 0
    with open(data_root / "nuscenes_infos_1sweeps_train.pkl", "rb") as f:
        assert [len(i["sweeps"]) for i in pickle.load(f)] == [0, 0]


def test_builder_without_devkit_or_tables_says_what_to_do(tmp_path, monkeypatch):
    create_infos = load_create_infos()
    with pytest.raises(SystemExit, match="no nuScenes tables|nuscenes-devkit"):
        create_infos.main(["nuscenes", "--root", str(tmp_path), "--version", VERSION, "--quiet"])


def test_scenes_outside_the_versions_splits_stop_before_writing(tmp_path):
    """Trainval scenes (scene-0001: train, scene-0003: val) laid out as v1.0-mini match none of its splits."""
    pytest.importorskip("nuscenes", reason="nuscenes-devkit not installed (pip install .[nuscenes])")
    data_root = write_nuscenes_tables(tmp_path, names=("scene-0001", "scene-0003"))
    before = sorted(p.name for p in data_root.iterdir())
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "create_infos.py"), "nuscenes", "--root",
                           str(tmp_path), "--version", VERSION, "--quiet"], capture_output=True, text=True,
                          env=dict(os.environ, PYTHONWARNINGS="ignore"))
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("create_infos nuscenes: none of the 2 scene(s) on disk is in v1.0-mini's splits "
                               "(mini_train, mini_val): scene-0001 (v1.0-trainval's train split), scene-0003 "
                               "(v1.0-trainval's val split)")
    assert "--version v1.0-trainval" in lines[0] and "--split all" in lines[0]
    assert "nuscenes_infos_10sweeps_all.pkl" in lines[0]
    assert sorted(p.name for p in data_root.iterdir()) == before  # nothing written

    # --split all: every scene on disk in one info file, which the reader takes through INFO_PATH
    create_infos = load_create_infos()
    assert create_infos.main(["nuscenes", "--root", str(tmp_path), "--version", VERSION, "--split", "all",
                              "--quiet"]) == 0
    assert sorted(set(p.name for p in data_root.iterdir()) - set(before)) == ["nuscenes_infos_10sweeps_all.pkl"]
    with open(data_root / "nuscenes_infos_10sweeps_all.pkl", "rb") as f:
        infos = pickle.load(f)
    assert [i["token"] for i in infos] == ["s0", "s1", "m0"]  # the samples written above, in table order
    cfg = nuscenes_cfg(tmp_path)
    cfg_from_list(["DATA_CONFIG.INFO_PATH.train", "nuscenes_infos_10sweeps_all.pkl"], cfg)
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    assert len(ds) == 3
    np.testing.assert_allclose(rows_with_intensity(ds.get_sample(1)["points"], 10.0)[:, :3], [IN_KEY_FRAME["L1"]],
                               atol=1e-5)


def test_scenes_partly_outside_the_splits_are_named(tmp_path, capsys):
    pytest.importorskip("nuscenes", reason="nuscenes-devkit not installed (pip install .[nuscenes])")
    data_root = write_nuscenes_tables(tmp_path, names=("scene-0061", "scene-0003"))  # mini_train, trainval val
    summary = load_create_infos()
    assert summary.main(["nuscenes", "--root", str(tmp_path), "--version", VERSION, "--quiet"]) == 0
    assert "1 scene(s) on disk are in none of v1.0-mini's splits and were left out: scene-0003" in capsys.readouterr().out
    with open(data_root / "nuscenes_infos_10sweeps_val.pkl", "rb") as f:
        assert pickle.load(f) == []
