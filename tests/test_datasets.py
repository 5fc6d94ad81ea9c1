"""Scan readers (processed Waymo, folder of scans), bad-file handling, and the label-free augmentations."""
import pickle
import re

import numpy as np
import pytest
from easydict import EasyDict

from pcdet_bevmae.config import ConfigError
from pcdet_bevmae.datasets import build_dataset
from pcdet_bevmae.datasets.dataset import collate_batch

SYMMETRIC_RANGE = [-3.2, -3.2, -2.0, 3.2, 3.2, 4.0]
TAG = "waymo_processed_data_v0_5_0"


def test_an_unknown_dataset_name_is_refused_with_every_name_a_config_can_give(tiny_cfg):
    cfg = tiny_cfg()
    cfg.DATA_CONFIG.DATASET = "LyftDataset"
    with pytest.raises(ConfigError) as err:
        build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES)
    listed = re.search(r"pcdet_bevmae reads \[(.*)\]", str(err.value)).group(1)
    assert sorted(name.strip(" '") for name in listed.split(",")) == [
        "CombinedDataset", "FolderDataset", "KittiDataset", "NuScenesDataset", "WaymoDataset"]


# ---------------------------------------------------------------------------------------------- Waymo

def waymo_frame(rng, n, seq_id, frame):
    """[n, 6] float32: x, y, z, raw intensity, elongation, NLZ flag (every third point in a no-label zone)."""
    xyz = rng.uniform([0.2, 0.2, -1.8], [6.2, 6.2, 3.8], size=(n, 3))
    intensity = rng.uniform(0, 5, size=(n, 1))           # raw values, well above 1: tanh must be applied
    elongation = rng.uniform(0, 2, size=(n, 1)) + 10 * seq_id + frame
    nlz = np.where(np.arange(n) % 3 == 0, 1.0, -1.0)[:, None]
    return np.concatenate([xyz, intensity, elongation, nlz], axis=1).astype(np.float32)


def write_waymo(root, rng):
    """Two sequences (4 and 3 frames); the second is stored without the `_with_camera_labels` suffix. Infos
    carry no `annos`. Returns {frame_id: raw npy array} in the concatenated info order."""
    (root / "ImageSets").mkdir(parents=True)
    (root / "ImageSets" / "train.txt").write_text(
        "segment-111_with_camera_labels.tfrecord\nsegment-222_with_camera_labels.tfrecord\n"
        "segment-333_never_processed.tfrecord\n")
    frames = {}
    for seq_id, (seq, n_frames) in enumerate([("segment-111_with_camera_labels", 4), ("segment-222", 3)]):
        seq_dir = root / TAG / seq
        seq_dir.mkdir(parents=True)
        infos = []
        for i in range(n_frames):
            raw = waymo_frame(rng, 40 + 5 * i, seq_id, i)
            np.save(seq_dir / f"{i:04d}.npy", raw)
            frame_id = f"{seq}_{i:03d}"
            frames[frame_id] = raw
            infos.append({"point_cloud": {"num_features": 5, "lidar_sequence": seq, "sample_idx": i},
                          "frame_id": frame_id,
                          "metadata": {"context_name": seq, "timestamp_micros": 1000 * i},
                          "pose": np.eye(4, dtype=np.float32)})
        with open(seq_dir / f"{seq}.pkl", "wb") as f:
            pickle.dump(infos, f)
    return frames


def waymo_cfg(tiny_cfg, root, interval=2, nlz_disabled=False, used=None):
    cfg = tiny_cfg()
    data = cfg.DATA_CONFIG
    data.DATA_PATH = str(root)
    data.SAMPLED_INTERVAL = EasyDict(train=interval, test=1)
    data.DISABLE_NLZ_FLAG_ON_POINTS = nlz_disabled
    if used is not None:
        data.POINT_FEATURE_ENCODING.used_feature_list = used
    return cfg


def expected_waymo_points(raw, nlz_disabled):
    """get_lidar by hand: columns 0..4, NLZ rows dropped unless disabled, tanh on intensity only."""
    rows = [r for r in raw if nlz_disabled or r[5] == -1]
    return np.array([[r[0], r[1], r[2], np.tanh(np.float64(r[3])), r[4]] for r in rows])


def test_waymo_sampled_interval_over_the_concatenated_infos(tmp_path, tiny_cfg):
    frames = write_waymo(tmp_path, np.random.default_rng(0))
    cfg = waymo_cfg(tiny_cfg, tmp_path, interval=2)
    assert cfg.DATA_CONFIG.DATASET == "WaymoDataset"
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    # 7 frames concatenated (4 + 3); every 2nd: 0, 2 of the first sequence, then 0, 2 of the second
    assert [info["frame_id"] for info in ds.infos] == [
        "segment-111_with_camera_labels_000", "segment-111_with_camera_labels_002", "segment-222_000",
        "segment-222_002"]
    assert len(ds) == 4
    ds1 = build_dataset(waymo_cfg(tiny_cfg, tmp_path, interval=1).DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    assert [info["frame_id"] for info in ds1.infos] == list(frames)
    ds3 = build_dataset(waymo_cfg(tiny_cfg, tmp_path, interval=3).DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    assert [info["frame_id"] for info in ds3.infos] == [list(frames)[i] for i in (0, 3, 6)]


@pytest.mark.parametrize("nlz_disabled", [False, True])
def test_waymo_nlz_and_tanh(tmp_path, tiny_cfg, nlz_disabled):
    frames = write_waymo(tmp_path, np.random.default_rng(1))
    cfg = waymo_cfg(tiny_cfg, tmp_path, interval=1, nlz_disabled=nlz_disabled)
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    for index, (frame_id, raw) in enumerate(frames.items()):
        sample = ds.get_sample(index)
        assert sample["frame_id"] == frame_id
        want = expected_waymo_points(raw, nlz_disabled)
        assert len(want) == (len(raw) if nlz_disabled else int((raw[:, 5] == -1).sum()))
        assert sample["points"].shape == (len(want), 5)
        np.testing.assert_allclose(sample["points"], want, rtol=1e-6, atol=1e-6)
        # the elongation column is untouched (tanh would squash these values, all >= 0 and some > 10)
        np.testing.assert_array_equal(sample["points"][:, 4], want[:, 4].astype(np.float32))
        assert sample["points"][:, 3].max() < 1.0 and raw[:, 3].max() > 1.0


def test_waymo_used_feature_list_selects_columns_through_the_pipeline(tmp_path, tiny_cfg):
    frames = write_waymo(tmp_path, np.random.default_rng(2))
    cfg = waymo_cfg(tiny_cfg, tmp_path, interval=1, nlz_disabled=True, used=["x", "y", "z", "elongation"])
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    assert ds.point_feature_encoder.num_point_features == 4
    item = ds[1]
    raw = list(frames.values())[1]
    want = np.concatenate([raw[:, :3], raw[:, 4:5]], axis=1)
    np.testing.assert_allclose(item["points"], want, rtol=1e-6)   # no shuffle, everything in range
    assert item["voxels"].shape[2] == 4
    assert item["frame_id"] == list(frames)[1] and item["bad_samples"] == []
    assert item["metadata"]["timestamp_micros"] == 1000


# ---------------------------------------------------------------------------------------------- folder

def folder_cfg(tiny_cfg, root, src=("x", "y", "z", "intensity"), used=("x", "y", "z", "intensity"),
               pcr=None, augment=None):
    cfg = tiny_cfg(pcr=pcr or SYMMETRIC_RANGE)
    data = cfg.DATA_CONFIG
    data.DATASET, data.DATA_PATH = "FolderDataset", str(root)
    data.SAMPLED_INTERVAL = EasyDict(train=1, test=1)
    data.POINT_FEATURE_ENCODING.src_feature_list = list(src)
    data.POINT_FEATURE_ENCODING.used_feature_list = list(used)
    if augment is not None:
        data.DATA_AUGMENTOR.AUG_CONFIG_LIST = [EasyDict(augment)]
    return cfg


def scan(rng, n=200, columns=4, radius=2.0):
    r = rng.uniform(0.3, radius, n)
    a = rng.uniform(0, 2 * np.pi, n)
    cols = [r * np.cos(a), r * np.sin(a), rng.uniform(-1.8, 3.8, n)]
    cols += [rng.uniform(0, 1, n) for _ in range(columns - 3)]
    return np.stack(cols, axis=1).astype(np.float32)


def test_folder_reads_bin_and_npy_with_the_feature_list(tmp_path, tiny_cfg):
    rng = np.random.default_rng(0)
    a, b = scan(rng), scan(rng, n=150)
    a.tofile(tmp_path / "a.bin")
    (tmp_path / "sub").mkdir()
    np.save(tmp_path / "sub" / "b.npy", b)
    (tmp_path / "notes.txt").write_text("not a scan")
    cfg = folder_cfg(tiny_cfg, tmp_path)
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    assert len(ds) == 2
    by_name = {ds.get_sample(i)["frame_id"]: ds.get_sample(i)["points"] for i in range(2)}
    assert set(by_name) == {"a.bin", "sub/b.npy"}
    np.testing.assert_array_equal(by_name["a.bin"], a)
    np.testing.assert_array_equal(by_name["sub/b.npy"], b)

    cfg = folder_cfg(tiny_cfg, tmp_path, used=("x", "y", "z"))
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    for i in range(2):
        item = ds[i]
        raw = {"a.bin": a, "sub/b.npy": b}[item["frame_id"]]
        np.testing.assert_array_equal(item["points"], raw[:, :3])
        assert item["voxels"].shape[2] == 3

    # a 5-column .bin read with a 5-name src list, intensity dropped by used_feature_list
    (tmp_path / "a.bin").unlink()
    c = scan(rng, columns=5)
    c.tofile(tmp_path / "c.bin")
    cfg = folder_cfg(tiny_cfg, tmp_path, src=("x", "y", "z", "intensity", "elongation"),
                     used=("x", "y", "z", "elongation"))
    np.save(tmp_path / "sub" / "b.npy", scan(rng, columns=5))
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    item = ds[[str(f.name) for f in ds.files].index("c.bin")]
    np.testing.assert_array_equal(item["points"], c[:, [0, 1, 2, 4]])


def test_bad_files_are_replaced_and_reported(tmp_path, tiny_cfg):
    rng = np.random.default_rng(1)
    scan(rng).tofile(tmp_path / "good1.bin")
    np.save(tmp_path / "good2.npy", scan(rng))
    np.arange(13, dtype=np.float32).tofile(tmp_path / "ragged.bin")       # 13 floats, 4 columns
    (tmp_path / "corrupt.npy").write_bytes(b"\x93NUMPY garbage" + bytes(range(50)))
    (tmp_path / "empty.bin").write_bytes(b"")
    (tmp_path / "empty.npy").write_bytes(b"")
    np.save(tmp_path / "wrongshape.npy", np.zeros((10, 3), np.float32))
    far = scan(rng)
    far[:, 0] += 50.0
    np.save(tmp_path / "outofrange.npy", far)                              # no point inside the range
    cfg = folder_cfg(tiny_cfg, tmp_path)
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    names = [f.name for f in ds.files]
    bad_names = {"ragged.bin", "corrupt.npy", "empty.bin", "empty.npy", "wrongshape.npy", "outofrange.npy"}
    assert set(names) == bad_names | {"good1.bin", "good2.npy"}

    items = []
    for name in sorted(bad_names):
        item = ds[names.index(name)]
        assert item["frame_id"] in ("good1.bin", "good2.npy")
        assert len(item["bad_samples"]) >= 1
        assert name in item["bad_samples"][0], item["bad_samples"]
        assert all(any(b in msg for b in bad_names) for msg in item["bad_samples"])
        items.append(item)
    assert "13" in next(m for i in items for m in i["bad_samples"] if "ragged.bin" in m)  # says what is wrong
    good = ds[names.index("good1.bin")]
    assert good["bad_samples"] == [] and good["frame_id"] == "good1.bin"
    batch = collate_batch([good] + items[:2])
    assert batch["bad_samples"] == items[0]["bad_samples"] + items[1]["bad_samples"]


def test_nonfinite_points_dropped_and_counted(tmp_path, tiny_cfg):
    rng = np.random.default_rng(2)
    pts = scan(rng, n=50)
    pts[3, 0] = np.nan
    pts[7, 2] = np.inf
    pts[11, 3] = np.nan           # only the intensity: the range filter would keep this row
    pts[20, 1] = -np.inf
    np.save(tmp_path / "nan.npy", pts)
    cfg = folder_cfg(tiny_cfg, tmp_path)
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    item = ds[0]
    assert item["num_nonfinite_points"] == 4
    keep = [i for i in range(50) if i not in (3, 7, 11, 20)]
    np.testing.assert_array_equal(item["points"], pts[keep])
    assert np.isfinite(item["voxels"]).all() and np.isfinite(item["bev_mask_points"]).all()
    np.save(tmp_path / "nan.npy", scan(rng, n=50))
    assert ds[0]["num_nonfinite_points"] == 0


# ---------------------------------------------------------------------------------------------- augmentation

def aug_dataset(tmp_path, tiny_cfg, augment, rng_seed=3):
    pts = scan(np.random.default_rng(rng_seed), n=120)
    np.save(tmp_path / "s.npy", pts)
    cfg = folder_cfg(tiny_cfg, tmp_path, augment=augment)
    return build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True), pts.astype(np.float64)


def test_rotation_by_hand(tmp_path, tiny_cfg):
    ds, pts = aug_dataset(tmp_path, tiny_cfg, {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [0.3, 0.3]})
    item = ds[0]
    assert item["noise_rot"] == pytest.approx(0.3)
    c, s = np.cos(0.3), np.sin(0.3)
    # counter-clockwise about z (OpenPCDet's rotate_points_along_z): x' = x c - y s, y' = x s + y c
    want = np.array([[x * c - y * s, x * s + y * c, z, i] for x, y, z, i in pts])
    np.testing.assert_allclose(item["points"], want, atol=1e-5)
    # a point on +x goes towards +y
    probe = np.array([[1.0, 0.0, 0.0, 0.5]], np.float32)
    np.save(tmp_path / "s.npy", probe)
    np.testing.assert_allclose(ds[0]["points"][0, :2], [c, s], atol=1e-6)


def test_scaling_by_hand(tmp_path, tiny_cfg):
    ds, pts = aug_dataset(tmp_path, tiny_cfg, {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [1.25, 1.25]})
    item = ds[0]
    assert item["noise_scale"] == pytest.approx(1.25)
    want = np.concatenate([pts[:, :3] * 1.25, pts[:, 3:]], axis=1)
    np.testing.assert_allclose(item["points"], want, atol=1e-5)


@pytest.mark.parametrize("axis,negated", [("x", 1), ("y", 0)])
def test_flip_by_hand(tmp_path, tiny_cfg, axis, negated):
    """Flip along x negates y; flip along y negates x (OpenPCDet's random_flip_along_x / _y)."""
    ds, pts = aug_dataset(tmp_path, tiny_cfg, {"NAME": "random_world_flip", "ALONG_AXIS_LIST": [axis]})
    seen = set()
    for epoch in range(30):
        item = ds[(epoch, 0)]
        flipped = item[f"flip_{axis}"]
        want = pts.copy()
        if flipped:
            want[:, negated] = -want[:, negated]
        np.testing.assert_allclose(item["points"], want, atol=1e-6)
        seen.add(flipped)
        if seen == {True, False}:
            break
    assert seen == {True, False}


def test_augmentation_repeats_under_the_same_key(tmp_path, tiny_cfg):
    ds, _ = aug_dataset(tmp_path, tiny_cfg, {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [-0.78, 0.78]})
    a, b, c = ds[(4, 0)], ds[(4, 0)], ds[(5, 0)]
    assert a["noise_rot"] == b["noise_rot"] != c["noise_rot"]
    np.testing.assert_array_equal(a["points"], b["points"])


def test_waymo_missing_frame_file_is_replaced_and_named(tmp_path, tiny_cfg):
    frames = write_waymo(tmp_path, np.random.default_rng(4))
    missing = tmp_path / TAG / "segment-222" / "0001.npy"
    missing.unlink()
    cfg = waymo_cfg(tiny_cfg, tmp_path, interval=1)
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    item = ds[list(frames).index("segment-222_001")]
    assert item["frame_id"] != "segment-222_001"
    assert len(item["bad_samples"]) == 1 and str(missing) in item["bad_samples"][0]
