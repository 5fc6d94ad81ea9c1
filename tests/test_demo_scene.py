import importlib.util
import pickle
from pathlib import Path

import numpy as np
import pytest

from pcdet_bevmae.demo import make_scene, sample_objects, write_folder, write_waymo_processed

HEIGHT = 1.9
SMALL = dict(num_beams=32, azimuth_steps=512)
EXACT = dict(range_noise=0.0, dropout=False, nlz_fraction=0.0)
REPO = Path(__file__).resolve().parents[1]


def objects(*boxes):
    """boxes: (name, x, y, l, w, h, heading), resting on the ground."""
    rows = np.array([b[1:] for b in boxes], dtype=float).reshape(-1, 6)
    return {"name": np.array([b[0] for b in boxes], dtype="<U10"),
            "location": np.column_stack([rows[:, :2], rows[:, 4] / 2]),
            "dimensions": rows[:, 2:5], "heading_angles": rows[:, 5]}


def single_beam(elevation_deg, azimuth_steps, objs, **kwargs):
    return make_scene(np.random.default_rng(0), num_beams=1, azimuth_steps=azimuth_steps,
                      vertical_fov=(elevation_deg, elevation_deg), sensor_height=HEIGHT,
                      objects=objs, **EXACT, **kwargs)


def sensor_range(points):
    return np.linalg.norm(points[:, :3].astype(np.float64) - [0, 0, HEIGHT], axis=1)


def in_rotated_box(xyz, center, dims, heading):
    d = xyz.astype(np.float64) - center
    c, s = np.cos(heading), np.sin(heading)
    along, across = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return (np.abs(along) <= dims[0] / 2) & (np.abs(across) <= dims[1] / 2) & (np.abs(d[:, 2]) <= dims[2] / 2)


@pytest.mark.parametrize("heading, face_x", [(0.0, 8.0), (np.pi / 2, 9.0), (np.pi, 8.0), (-np.pi / 2, 9.0)])
def test_box_front_face_range(heading, face_x):
    # A 4 x 2 m car ahead on +x, and a taller box behind it that the car must hide.
    objs = objects(("Vehicle", 10, 0, 4, 2, 1.6, heading), ("Vehicle", 20, 0, 4, 2, 3.0, 0.0))
    theta = np.deg2rad(5.0)
    points, boxes = single_beam(-5.0, 4, objs)
    assert len(points) == 4
    ahead = points[np.argmax(points[:, 0])]
    assert ahead[0] == pytest.approx(face_x, abs=1e-4)
    assert ahead[1] == pytest.approx(0.0, abs=1e-4)
    assert sensor_range(ahead[None])[0] == pytest.approx(face_x / np.cos(theta), abs=1e-4)
    assert ahead[2] == pytest.approx(HEIGHT - face_x * np.tan(theta), abs=1e-4)
    assert boxes["num_points_in_gt"].tolist() == [1, 0]
    # The other three azimuths (90, 180, 270 degrees) see the ground.
    others = points[points[:, 0] < face_x - 1]
    assert np.allclose(np.hypot(others[:, 0], others[:, 1]), HEIGHT / np.tan(theta), atol=1e-4)


def test_box_off_axis_and_across_azimuth_wrap():
    # Box on +y (column 90 degrees) and a wide wall straddling azimuth 0 / 360.
    objs = objects(("Pedestrian", 0, 6, 0.8, 0.8, 1.8, 0.3), ("Wall", 12, 0, 1.0, 30.0, 5.0, 0.0))
    points, boxes = single_beam(-3.0, 360, objs)
    on_wall = np.abs(points[:, 0] - 11.5) < 1e-4
    expected = np.abs(np.rad2deg(np.arctan2(15.0, 11.5))) * 2  # degrees of azimuth the wall covers
    assert abs(on_wall.sum() - expected) <= 2
    assert boxes["num_points_in_gt"][0] > 0
    assert len(boxes["name"]) == 1  # walls are not labelled


@pytest.mark.parametrize("elevation_deg", [-2.0, -5.0, -10.0, -17.0])
def test_ground_hit_distance(elevation_deg):
    points, _ = single_beam(elevation_deg, 16, objects())
    assert len(points) == 16
    theta = np.deg2rad(-elevation_deg)
    assert np.allclose(np.hypot(points[:, 0], points[:, 1]), HEIGHT / np.tan(theta), atol=1e-4)
    assert np.allclose(points[:, 2], 0.0, atol=1e-5)


@pytest.mark.parametrize("elevation_deg", [-1.0, 0.0, 3.0])
def test_misses_give_no_points(elevation_deg):
    # At 1 degree down the ground is 109 m away, beyond the 75 m range.
    points, _ = single_beam(elevation_deg, 16, objects())
    assert len(points) == 0


def test_box_covering_sensor_is_rejected():
    with pytest.raises(ValueError):
        single_beam(-5.0, 4, objects(("Vehicle", 1, 0, 4, 2, 1.6, 0.0)))


def test_random_scene_points_are_valid():
    points, boxes = make_scene(np.random.default_rng(1), **SMALL)
    assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 6
    assert len(points) > 0.5 * SMALL["num_beams"] * SMALL["azimuth_steps"]
    assert np.isfinite(points).all()
    assert sensor_range(points).max() <= 75.0 + 1e-3
    assert set(np.unique(points[:, 5])) == {-1.0, 1.0}
    assert 0 < (points[:, 5] == 1).mean() < 0.05
    assert points[:, 3].min() >= 0 and points[:, 4].min() >= 0 and points[:, 4].max() <= 1.5
    assert set(boxes["name"]) <= {"Vehicle", "Pedestrian", "Cyclist"}
    k = len(boxes["name"])
    assert boxes["gt_boxes_lidar"].shape == (k, 9)
    assert np.allclose(boxes["location"][:, 2], boxes["dimensions"][:, 2] / 2)
    assert np.all(boxes["gt_boxes_lidar"][:, 7:] == 0)


def test_num_points_in_gt_matches_brute_force_count():
    points, boxes = make_scene(np.random.default_rng(2), num_beams=32, azimuth_steps=1024)
    counts = [in_rotated_box(points[:, :3], c, d, h).sum()
              for c, d, h in zip(boxes["location"], boxes["dimensions"], boxes["heading_angles"])]
    assert sum(counts) > 100
    assert boxes["num_points_in_gt"].tolist() == counts


def test_sampled_boxes_do_not_overlap_or_touch_the_path():
    rng = np.random.default_rng(3)
    objs = sample_objects(rng, path_length=10.0, clear_radius=2.5)
    probe = rng.uniform([-80, -80, 0], [90, 80, 0.5], size=(200_000, 3))
    probe[:, 2] = 0.1
    inside = np.stack([in_rotated_box(probe, c, d, h) for c, d, h in
                       zip(objs["location"], objs["dimensions"], objs["heading_angles"])])
    assert inside.sum(0).max() <= 1
    # Distance from each probe to the segment (0, 0)-(10, 0).
    to_path = np.hypot(probe[:, 0] - np.clip(probe[:, 0], 0, 10), probe[:, 1])
    assert not inside[:, to_path < 2.5].any()


def test_dropout_thins_far_returns():
    objs = sample_objects(np.random.default_rng(4))
    rng = np.random.default_rng(5)
    full, _ = make_scene(rng, objects=objs, **SMALL, range_noise=0.0, dropout=False)
    thinned, _ = make_scene(rng, objects=objs, **SMALL, range_noise=0.0, dropout=True)
    bins = [0, 15, 40, 75]
    ratio = np.histogram(sensor_range(thinned), bins)[0] / np.histogram(sensor_range(full), bins)[0]
    assert ratio[0] > ratio[1] > ratio[2]
    assert ratio[0] > 0.9 and ratio[2] < 0.8


def write_small(out, num_sequences=2, frames=2, seed=0, **kwargs):
    return write_waymo_processed(out, num_sequences, frames, seed, num_beams=16, azimuth_steps=256,
                                 progress=False, **kwargs)


def load_sequence(out, name, tag="waymo_processed_data_v0_5_0"):
    seq_dir = out / tag / name
    with open(seq_dir / f"{name}.pkl", "rb") as f:
        infos = pickle.load(f)
    return seq_dir, infos


def test_waymo_layout(tmp_path):
    summary = write_small(tmp_path, num_sequences=3, frames=2)
    names = [f"segment-demo{i:03d}_with_camera_labels" for i in range(3)]
    assert summary["sequences"] == names and summary["num_frames"] == 6
    train = (tmp_path / "ImageSets" / "train.txt").read_text().split()
    val = (tmp_path / "ImageSets" / "val.txt").read_text().split()
    assert train == [f"{n}.tfrecord" for n in names[:2]] and val == [f"{names[2]}.tfrecord"]
    for name in names:
        seq_dir, infos = load_sequence(tmp_path, name)
        assert sorted(p.name for p in seq_dir.iterdir()) == ["0000.npy", "0001.npy", f"{name}.pkl"]
        assert isinstance(infos, list) and len(infos) == 2
        for idx, info in enumerate(infos):
            points = np.load(seq_dir / f"{idx:04d}.npy")
            assert points.dtype == np.float32 and points.shape[1] == 6
            assert info["point_cloud"] == {"num_features": 5, "lidar_sequence": name, "sample_idx": idx}
            assert info["frame_id"] == f"{name}_{idx:03d}"
            assert info["metadata"]["context_name"] == name
            assert isinstance(info["metadata"]["timestamp_micros"], int)
            assert info["image"] == {"image_shape_0": (1280, 1920), "image_shape_1": (1280, 1920),
                                     "image_shape_2": (1280, 1920), "image_shape_3": (886, 1920),
                                     "image_shape_4": (886, 1920)}
            assert info["pose"].shape == (4, 4) and info["pose"].dtype == np.float32
            assert len(info["num_points_of_each_lidar"]) == 5
            assert sum(info["num_points_of_each_lidar"]) == len(points)
            annos = info["annos"]
            assert set(annos) == {"name", "difficulty", "dimensions", "location", "heading_angles", "obj_ids",
                                  "tracking_difficulty", "num_points_in_gt", "speed_global", "accel_global",
                                  "gt_boxes_lidar"}
            k = len(annos["name"])
            assert annos["gt_boxes_lidar"].shape == (k, 9) and annos["speed_global"].shape == (k, 2)
            assert all(len(annos[key]) == k for key in annos)
        # The ego drives forward along its own x axis, and static objects keep their ids.
        step = np.linalg.inv(infos[0]["pose"].astype(np.float64)) @ infos[1]["pose"]
        assert step[0, 3] > 0.3 and abs(step[1, 3]) < 1e-3
        assert timestamps_increase(infos)


def timestamps_increase(infos):
    stamps = [info["metadata"]["timestamp_micros"] for info in infos]
    return all(b > a for a, b in zip(stamps, stamps[1:]))


def test_static_objects_are_fixed_in_the_global_frame(tmp_path):
    write_small(tmp_path, num_sequences=1, frames=3)
    _, infos = load_sequence(tmp_path, "segment-demo000_with_camera_labels")
    seen = {}
    for info in infos:
        pose = info["pose"].astype(np.float64)
        for oid, loc in zip(info["annos"]["obj_ids"], info["annos"]["location"]):
            world = pose[:3, :3] @ loc + pose[:3, 3]
            seen.setdefault(oid, world)
            assert np.allclose(seen[oid], world, atol=1e-2)
    assert len(seen) > 0


def test_waymo_single_sequence_and_no_annos(tmp_path):
    write_small(tmp_path, num_sequences=1, frames=1, with_annos=False, processed_tag="custom_tag")
    name = "segment-demo000_with_camera_labels"
    for split in ("train", "val"):
        assert (tmp_path / "ImageSets" / f"{split}.txt").read_text().split() == [f"{name}.tfrecord"]
    _, infos = load_sequence(tmp_path, name, tag="custom_tag")
    assert "annos" not in infos[0]


def test_waymo_writer_is_deterministic(tmp_path):
    for out, seed in (("a", 7), ("b", 7), ("c", 8)):
        write_small(tmp_path / out, num_sequences=1, frames=2, seed=seed)
    seq = Path("waymo_processed_data_v0_5_0") / "segment-demo000_with_camera_labels"
    a, b, c = (np.load(tmp_path / out / seq / "0001.npy") for out in "abc")
    assert np.array_equal(a, b)
    assert a.shape != c.shape or not np.array_equal(a, c)
    pkl = f"{seq.name}.pkl"
    assert (tmp_path / "a" / seq / pkl).read_bytes() == (tmp_path / "b" / seq / pkl).read_bytes()


@pytest.mark.parametrize("fmt, num_features", [("bin", 5), ("bin", 4), ("npy", 6)])
def test_write_folder(tmp_path, fmt, num_features):
    kwargs = dict(fmt=fmt, num_features=num_features, num_beams=16, azimuth_steps=256, progress=False)
    write_folder(tmp_path / "a", 2, seed=3, **kwargs)
    write_folder(tmp_path / "b", 2, seed=3, **kwargs)
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == [f"00000{i}.{fmt}" for i in range(2)]
    for i in range(2):
        name = f"{i:06d}.{fmt}"
        scans = [np.fromfile(tmp_path / d / name, np.float32).reshape(-1, num_features) if fmt == "bin"
                 else np.load(tmp_path / d / name) for d in "ab"]
        assert scans[0].shape[1] == num_features and len(scans[0]) > 1000
        assert np.array_equal(scans[0], scans[1])
        reference, _ = make_scene(np.random.default_rng([3, i]), num_beams=16, azimuth_steps=256)
        assert np.array_equal(scans[0], reference[:, :num_features])


def test_cli_writes_then_skips(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("make_demo_data", REPO / "tools" / "make_demo_data.py")
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    argv = ["--out", str(tmp_path), "--num_frames", "3", "--frames_per_sequence", "2",
            "--num_beams", "8", "--azimuth_steps", "128", "--quiet"]
    cli.main(argv)
    assert "wrote 3 waymo frames" in capsys.readouterr().out
    assert len(list(tmp_path.glob("waymo_processed_data_v0_5_0/*/*.npy"))) == 3
    cli.main(argv)
    assert "already holds 3" in capsys.readouterr().out
    cli.main(argv[:3] + ["2"] + argv[4:])  # fewer frames: regenerated, no stale frame left behind
    assert len(list(tmp_path.glob("waymo_processed_data_v0_5_0/*/*.npy"))) == 2
