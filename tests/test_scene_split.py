"""tools/split_scene.py: time-ordered parts of a scene that share no object, on hand-made infos and tables.

The scene: five frames s0..s4 at t = 10.0, 10.5, 11.0, 11.5, 12.0 s, listed out of time order in two info files
(train: s3, s0, s4; val: s1, s2). Parts first=0-1 (s0, s1) and second=3-4 (s3, s4); s2 is the gap.
Instances: car1 in s0, s3, s4; bike in s1 (a table annotation the infos left out, no points) and in s3; ped2 in s1;
truck in s2 (the gap) and s4; barrier in s3; ped in s4. So `second` loses car1 and bike (three boxes) and keeps
barrier, ped and truck (the gap does not count).

Points cut (margin 0.3 m: a box grows by 0.15 m each side), worked out by hand:
- s3, car1 at (0, 10, 0), l 4, w 2, h 1.5, yaw 90 deg: its length runs along y, so the enlarged box is
  |x| <= 1.15, |y - 10| <= 2.15, |z| <= 0.9. Cut: (0.5, 11.5, 0.2), (1.1, 10, 0), (0, 10, 0.85), (0, 12.1, 0).
  Kept: (1.8, 10, 0) (inside the box if the yaw were ignored), (1.2, 10, 0), (0, 10, 0.95), (0, 12.2, 0),
  (0, 10, -1.0). bike at (-10, -10, 0), l 2, w 1, h 1: cut (-10, -10, 0), (-10.5, -10.2, 0.1); kept
  (-11.2, -10, 0) (|dx| 1.2 > 1.15). Ground (30, 30, -1.7) kept. 6 of 13 points cut.
  The barrier at (2, 10, 0), l 2, w 1, h 1 holds (1.8, 10, 0), (1.1, 10, 0), (1.2, 10, 0): it loses (1.1, 10, 0),
  so its num_lidar_pts goes 3 -> 2.
- s4, car1 at (10, 0, 0), yaw 30 deg: a point's offset (dx, dy) is at along = 0.866 dx + 0.5 dy,
  across = -0.5 dx + 0.866 dy. (11.65, 0.95, 0): along 1.904, across -0.002 -> cut (with yaw -30 deg across would
  be 1.648: kept). (11.65, -0.95, 0): across -1.648 -> kept (inside with yaw -30 deg). (10, 0, 0.5) cut.
  (11.82, 1.05, 0): along 2.101 (outside the box, inside the margin) -> cut. Ped, truck and ground points kept.
  3 of 8 points cut.
"""
import hashlib
import importlib.util
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import run_python
from pcdet_bevmae.datasets.scene_split import SplitError, check_parts, parse_part, points_in_box, split_scene

REPO = Path(__file__).resolve().parents[1]
VERSION = "v1.0-mini"
SHARED_SCENE = REPO.parent / "shared" / "data" / "nuscenes-mini-scene-0916"
DEG = np.pi / 180

# token -> timestamp (s)
TIMES = {"s0": 10.0, "s1": 10.5, "s2": 11.0, "s3": 11.5, "s4": 12.0}
# (annotation, sample, instance, name in the infos or None if the infos left it out, box x y z l w h yaw, lidar pts)
ANNOTATIONS = [
    ("a0", "s0", "car1", "car", (5, 5, 0, 4, 2, 1.5, 0), 2),
    ("a1", "s1", "bike", None, None, 0),
    ("a9", "s1", "ped2", "pedestrian", (3, -3, 0, 0.8, 0.8, 1.8, 0), 1),
    ("a2", "s2", "truck", "truck", (-20, 0, 0.5, 8, 2.5, 3, 0), 1),
    ("a3", "s3", "car1", "car", (0, 10, 0, 4, 2, 1.5, 90 * DEG), 4),
    ("a4", "s3", "bike", "bicycle", (-10, -10, 0, 2, 1, 1, 0), 2),
    ("a5", "s3", "barrier", "barrier", (2, 10, 0, 2, 1, 1, 0), 3),
    ("a6", "s4", "car1", "car", (10, 0, 0, 4, 2, 1.5, 30 * DEG), 3),
    ("a7", "s4", "ped", "pedestrian", (5, 5, 0, 0.8, 0.8, 1.8, 0), 2),
    ("a8", "s4", "truck", "truck", (-20, 0, 0.5, 8, 2.5, 3, 0), 1),
]
# scans: xyz per point; the 5th column (ring) numbers the points
SCANS = {
    "s0": [(5, 5, 0), (5.5, 5, 0), (20, 0, -1.7)],
    "s1": [(3, -3, 0), (15, 15, -1.7)],
    "s2": [(-20, 0, 0.5), (1, 1, 1)],
    "s3": [(0.5, 11.5, 0.2), (1.8, 10, 0), (1.1, 10, 0), (1.2, 10, 0), (0, 10, 0.85), (0, 10, 0.95), (0, 12.1, 0),
           (0, 12.2, 0), (-10, -10, 0), (-10.5, -10.2, 0.1), (-11.2, -10, 0), (30, 30, -1.7), (0, 10, -1.0)],
    "s4": [(11.65, 0.95, 0), (11.65, -0.95, 0), (10, 0, 0.5), (5, 5, 0), (5.2, 5.1, 0.5), (-20, 0, 0.5),
           (11.82, 1.05, 0), (30, -30, -1.7)],
}
KEPT_POINTS = {"s3": [1, 3, 5, 7, 10, 11, 12], "s4": [1, 3, 4, 5, 7]}  # by hand, module docstring


def scan(token):
    rows = [(*xyz, 10.0 * k, k) for k, xyz in enumerate(SCANS[token])]
    return np.array(rows, dtype=np.float32)


def lidar_path(token):
    return f"samples/LIDAR_TOP/n000__LIDAR_TOP__{int(TIMES[token] * 1e6)}.pcd.bin"


def make_info(token):
    rows = [a for a in ANNOTATIONS if a[1] == token and a[3] is not None]
    n = len(rows)
    return {"lidar_path": lidar_path(token), "token": token, "sweeps": [], "timestamp": TIMES[token],
            "ref_from_car": np.eye(4), "car_from_global": np.eye(4) * 2,
            "gt_boxes": np.array([[*a[4], 0.1 * k, -0.1 * k] for k, a in enumerate(rows)]).reshape(n, 9),
            "gt_boxes_velocity": np.array([[0.1 * k, -0.1 * k, 0.0] for k in range(n)]).reshape(n, 3),
            "gt_names": np.array([a[3] for a in rows], dtype="<U32"),
            "gt_boxes_token": np.array([a[0] for a in rows], dtype="<U32"),
            "num_lidar_pts": np.array([a[5] for a in rows], dtype=np.int64),
            "num_radar_pts": np.array([k + 1 for k in range(n)], dtype=np.int64)}


def write_source(root):
    """DATA_PATH root: v1.0-mini/{two info files, scans, v1.0-mini/sample_annotation.json}."""
    data_root = root / VERSION
    for token in TIMES:
        (data_root / lidar_path(token)).parent.mkdir(parents=True, exist_ok=True)
        scan(token).tofile(data_root / lidar_path(token))
    with open(data_root / "nuscenes_infos_1sweeps_train.pkl", "wb") as f:
        pickle.dump([make_info(t) for t in ("s3", "s0", "s4")], f)
    with open(data_root / "nuscenes_infos_1sweeps_val.pkl", "wb") as f:
        pickle.dump([make_info(t) for t in ("s1", "s2")], f)
    (data_root / VERSION).mkdir()
    records = [{"token": a[0], "sample_token": a[1], "instance_token": a[2]} for a in ANNOTATIONS]
    (data_root / VERSION / "sample_annotation.json").write_text(json.dumps(records))
    return data_root


def load_tool():
    spec = importlib.util.spec_from_file_location("split_scene_tool", REPO / "tools" / "split_scene.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def read_part(out, name):
    with open(out / name / VERSION / "nuscenes_infos_1sweeps_train.pkl", "rb") as f:
        return pickle.load(f)


def run_tool(src, out, *extra):
    return load_tool().main(["--data", str(src), "--version", VERSION, "--out", str(out), "--part", "first=0-1",
                             "--part", "second=3-4", "--quiet", *extra])


def test_the_second_part_loses_the_objects_of_the_first(tmp_path):
    data_root = write_source(tmp_path / "src")
    out = tmp_path / "out"
    assert run_tool(tmp_path / "src", out) == 0

    # time order, not file order: first = s0, s1; second = s3, s4
    first, second = read_part(out, "first"), read_part(out, "second")
    assert [i["token"] for i in first] == ["s0", "s1"] and [i["token"] for i in second] == ["s3", "s4"]
    assert not any((out / p / VERSION / lidar_path("s2")).exists() for p in ("first", "second"))

    # the first part is as it was: the same labels, the scans links to the source files
    for info in first:
        original = make_info(info["token"])
        assert sorted(info) == sorted(original)
        for key in original:
            np.testing.assert_array_equal(info[key], original[key])
        path = out / "first" / VERSION / info["lidar_path"]
        assert path.is_symlink() and path.resolve() == (data_root / info["lidar_path"]).resolve()

    # labels: s3 keeps the barrier only (row 2 of 3), s4 keeps ped and truck (rows 1, 2 of 3), every array alike
    s3, s4 = second
    assert list(s3["gt_boxes_token"]) == ["a5"] and list(s3["gt_names"]) == ["barrier"]
    assert list(s4["gt_boxes_token"]) == ["a7", "a8"] and list(s4["gt_names"]) == ["pedestrian", "truck"]
    for info, rows in ((s3, [2]), (s4, [1, 2])):
        original = make_info(info["token"])
        for key in ("gt_boxes", "gt_boxes_velocity", "num_radar_pts"):
            np.testing.assert_array_equal(info[key], original[key][rows])
        assert info["gt_boxes"].shape == (len(rows), 9)
        assert info["lidar_path"] == original["lidar_path"]
        np.testing.assert_array_equal(info["car_from_global"], np.eye(4) * 2)
    assert list(s3["num_lidar_pts"]) == [2]  # the barrier lost (1.1, 10, 0) to car1's margin: 3 -> 2
    assert list(s4["num_lidar_pts"]) == [2, 1]

    # points: exactly the hand-listed ones are left, unchanged, in order; the files are new float32 x 5 scans
    for info in second:
        path = out / "second" / VERSION / info["lidar_path"]
        assert path.is_file() and not path.is_symlink()
        left = np.fromfile(path, dtype=np.float32).reshape(-1, 5)
        np.testing.assert_array_equal(left, scan(info["token"])[KEPT_POINTS[info["token"]]])
    assert (data_root / lidar_path("s3")).stat().st_size == 13 * 5 * 4  # the source is untouched

    split = json.loads((out / "split.json").read_text())
    part = split["parts"]["second"]
    assert part["instances_removed"] == ["bike", "car1"] and part["boxes_removed"] == 3
    assert part["boxes_removed_per_class"] == {"bicycle": 1, "car": 2}
    assert part["points_removed"] == 6 + 3 and part["frames_rewritten"] == 2
    assert part["kept_boxes_with_points_cut"] == 1
    assert part["boxes_per_class"] == {"barrier": 1, "pedestrian": 1, "truck": 1}
    assert split["parts"]["first"]["points_removed"] == 0 and split["parts"]["first"]["instances_removed"] == []
    assert split["parts"]["first"]["boxes_per_class"] == {"car": 1, "pedestrian": 1}
    assert part["frame_indices"] == [3, 4] and part["sample_tokens"] == ["s3", "s4"]
    assert part["timestamps"] == [11.5, 12.0] and split["gap_frames"] == [2] and split["frames"] == 5
    for name in ("first", "second"):
        for file_name, digest in split["parts"][name]["info_files_sha256"].items():
            assert hashlib.sha256((out / name / VERSION / file_name).read_bytes()).hexdigest() == digest
    lists = json.dumps({"first": ["s0", "s1"], "second": ["s3", "s4"]}, sort_keys=True)
    assert split["frame_list_sha256"] == hashlib.sha256(lists.encode()).hexdigest()
    with open(out / "second" / VERSION / "nuscenes_infos_1sweeps_val.pkl", "rb") as f:
        assert pickle.load(f) == []


def test_boxes_in_range_and_a_later_part_given_first(tmp_path):
    write_source(tmp_path / "src")
    # |x|, |y| <= 15 and >= 1 lidar point: the truck at x = -20 is out
    split = split_scene(tmp_path / "src", VERSION, ["first=0-1", "second=3-4"], tmp_path / "a", count_xy=15)
    assert split["parts"]["second"]["boxes_per_class_in_range"] == {"barrier": 1, "pedestrian": 1}
    # given first, `second` keeps everything and `first` loses the boxes of car1 (in s0); bike is in s3 too, but
    # s1's bike has no box in the infos, so there is nothing to drop; ped2 was never in s3, s4
    split = split_scene(tmp_path / "src", VERSION, ["second=3-4", "first=0-1"], tmp_path / "b")
    assert split["parts"]["second"]["boxes_removed"] == 0
    assert split["parts"]["first"]["instances_removed"] == ["car1"]
    assert split["parts"]["first"]["points_removed"] == 2  # (5, 5, 0) and (5.5, 5, 0) in car1 at (5, 5, 0)
    first = read_part(tmp_path / "b", "first")
    assert [list(i["gt_names"]) for i in first] == [[], ["pedestrian"]] and first[0]["gt_boxes"].shape == (0, 9)


@pytest.mark.parametrize("specs, message", [
    (["a=0-2", "b=2-3"], "overlap at frame\\(s\\) 2-2"),
    (["a=0-1", "b=3-5"], "outside the 5 frames \\(indices 0-4\\)"),
    (["a=0-1", "a=3-4"], "more than once"),
    (["a=3-1"], "is empty"),
    (["a=0..1"], "expected NAME=FIRST-LAST"),
    ([], "no --part"),
])
def test_bad_part_specs_are_refused_before_writing(tmp_path, specs, message):
    write_source(tmp_path / "src")
    with pytest.raises(SplitError, match=message):
        split_scene(tmp_path / "src", VERSION, specs, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_check_parts_on_its_own():
    check_parts([parse_part("a=0-13"), parse_part("b=16-26"), parse_part("c=29-40")], 41)
    with pytest.raises(SplitError, match="outside the 40 frames"):
        check_parts([parse_part("c=29-40")], 40)
    with pytest.raises(SplitError, match="a=10-20 and b=0-10 overlap at frame\\(s\\) 10-10"):
        check_parts([parse_part("a=10-20"), parse_part("b=0-10")], 41)


def test_points_in_a_rotated_box():
    box = [10, 0, 0, 4, 2, 1.5, 30 * DEG]
    pts = np.array([[11.65, 0.95, 0], [11.65, -0.95, 0], [11.82, 1.05, 0]])
    assert points_in_box(pts, box).tolist() == [True, False, False]
    assert points_in_box(pts, box, margin=0.3).tolist() == [True, False, True]


def test_sweeps_non_empty_out_and_force(tmp_path):
    data_root = write_source(tmp_path / "src")
    out = tmp_path / "out"
    assert run_tool(tmp_path / "src", out) == 0
    digest = json.loads((out / "split.json").read_text())["parts"]["second"]["info_files_sha256"]
    with pytest.raises(SystemExit, match="not empty; pass --force"):
        run_tool(tmp_path / "src", out)
    assert run_tool(tmp_path / "src", out, "--force") == 0
    assert json.loads((out / "split.json").read_text())["parts"]["second"]["info_files_sha256"] == digest

    with open(data_root / "nuscenes_infos_1sweeps_val.pkl", "rb") as f:
        infos = pickle.load(f)
    infos[0]["sweeps"] = [{"lidar_path": "sweeps/LIDAR_TOP/x.pcd.bin"}]
    with open(data_root / "nuscenes_infos_1sweeps_val.pkl", "wb") as f:
        pickle.dump(infos, f)
    with pytest.raises(SplitError, match="--max_sweeps 1"):
        split_scene(tmp_path / "src", VERSION, ["a=0-1"], tmp_path / "out2")


def test_the_probe_reads_the_parts(tmp_path):
    from pcdet_bevmae.config import cfg_from_yaml_file
    from pcdet_bevmae.probe.features import open_frames

    write_source(tmp_path / "src")
    out = tmp_path / "out"
    assert run_tool(tmp_path / "src", out) == 0
    data = cfg_from_yaml_file(REPO / "cfgs" / "dataset_configs" / "nuscenes_dataset.yaml")
    data.DATA_PATH, data.VERSION, data.MAX_SWEEPS = str(out / "first"), VERSION, 1
    data.INFO_PATH = {"train": ["nuscenes_infos_1sweeps_train.pkl"], "test": ["nuscenes_infos_1sweeps_val.pkl"]}
    train, held = open_frames(data, val_data_path=out / "second")
    assert [held.info(k)["token"] for k in range(len(held))] == ["s3", "s4"]
    points = held.dataset.get_lidar_with_sweeps(held.indices[1])
    np.testing.assert_allclose(points[:, :4], scan("s4")[KEPT_POINTS["s4"], :4])
    trained_on = [train.info(k)["token"] for k in range(len(train))]
    assert trained_on and set(trained_on) <= {"s0", "s1"}  # the head trains on the first part's frames only


def test_help():
    proc = run_python(REPO / "tools" / "split_scene.py", ["--help"])
    assert proc.returncode == 0 and "--part NAME=FIRST-LAST" in proc.stdout


@pytest.mark.skipif(not SHARED_SCENE.is_dir(), reason="the shared nuScenes scene is not here")
def test_real_scene_parts_share_no_instance(tmp_path):
    pytest.importorskip("nuscenes", reason="nuscenes-devkit not installed")
    script = REPO / "tools" / "scripts" / "make_real_nuscenes.sh"
    proc = subprocess.run(["bash", str(script), str(SHARED_SCENE), str(tmp_path)], capture_output=True, text=True,
                          env=dict(os.environ, PYTHON=sys.executable, OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    tables = tmp_path / "nuscenes_0916" / VERSION / VERSION
    instance_of = {a["token"]: a["instance_token"]
                   for a in json.loads((tables / "sample_annotation.json").read_text())}
    split = json.loads((tmp_path / "real0916_test" / "split.json").read_text())
    assert [p["num_frames"] for p in split["parts"].values()] == [14, 12]
    seen = set()
    for name, part in split["parts"].items():
        infos = read_part(tmp_path / "real0916_test", name)
        mine = {instance_of[t] for info in infos for t in info["gt_boxes_token"]}
        assert not mine & seen
        seen |= mine
        for info in infos:
            path = tmp_path / "real0916_test" / name / VERSION / info["lidar_path"]
            assert np.fromfile(path, dtype=np.float32).size % 5 == 0
    validation = json.loads((tmp_path / "real0916_val" / "split.json").read_text())
    assert [p["num_frames"] for p in validation["parts"].values()] == [11]
