"""CombinedDataset: several sources (processed Waymo, nuScenes infos, a folder of scans) with per-source weights,
readers and augmentation, one voxel geometry and one feature list; written here on tiny data."""
import copy
import pickle
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_bevmae.config import ConfigError, cfg_from_yaml_file
from pcdet_bevmae.datasets import build_dataloader, build_dataset
from pcdet_bevmae.engine.trainer import load_data_to_device
from pcdet_bevmae.models import build_network
from pcdet_bevmae.processor.sample_rng import (STREAM_AUGMENT, STREAM_MASK, STREAM_REPLACE, STREAM_SHUFFLE,
                                               STREAM_SOURCE_SWEEPS, STREAM_SOURCES, STREAM_SWEEPS, SampleContext,
                                               make_rng_key)
from pcdet_bevmae.schema import validate_config

REPO = Path(__file__).resolve().parents[1]
TAG = "waymo_processed_data_v0_5_0"
RANGE = [-3.2, -3.2, -2.0, 3.2, 3.2, 4.0]  # 64 x 64 x 40 voxels of 0.1 x 0.1 x 0.15 m, 8 x 8 BEV cells


def cloud(rng, n, marker):
    """xyz inside RANGE (well away from the 1 m ego square) and a 4th column marking the frame."""
    r = rng.uniform(1.2, 3.0, n)
    a = rng.uniform(0, 2 * np.pi, n)
    xyz = np.stack([r * np.cos(a) * 0.7, r * np.sin(a) * 0.7, rng.uniform(-1.5, 1.5, n)], axis=1)
    return np.concatenate([xyz, np.full((n, 1), marker)], axis=1).astype(np.float32)


def write_sources(root, rng):
    """Waymo: 4 frames; nuScenes: 2 key frames without sweeps; folder: 3 scans. Every frame has its own number of
    points, which tells it apart after augmentation: 100 + i for Waymo, 200 + i for nuScenes, 300 + i for the
    folder (the marker, also stored in the 4th column). Returns {marker: xyz}."""
    raw = {}
    seq = "segment-1_with_camera_labels"
    (root / "waymo" / "ImageSets").mkdir(parents=True)
    for split in ("train", "val"):
        (root / "waymo" / "ImageSets" / f"{split}.txt").write_text(f"{seq}.tfrecord\n")
    seq_dir = root / "waymo" / TAG / seq
    seq_dir.mkdir(parents=True)
    infos = []
    for i in range(4):
        pts = cloud(rng, 100 + i, 100 + i)
        raw[100 + i] = pts[:, :3]
        n = len(pts)
        np.save(seq_dir / f"{i:04d}.npy", np.concatenate([pts[:, :3], np.full((n, 1), 0.5), pts[:, 3:],
                                                          -np.ones((n, 1))], axis=1).astype(np.float32))
        infos.append({"point_cloud": {"num_features": 5, "lidar_sequence": seq, "sample_idx": i},
                      "frame_id": f"{seq}_{i:03d}", "pose": np.eye(4, dtype=np.float32)})
    with open(seq_dir / f"{seq}.pkl", "wb") as f:
        pickle.dump(infos, f)

    nus = root / "nuscenes" / "v1.0-mini"
    (nus / "samples").mkdir(parents=True)
    nus_infos = []
    for i in range(2):
        pts = cloud(rng, 200 + i, 200 + i)
        raw[200 + i] = pts[:, :3]
        ring = np.zeros((len(pts), 1), np.float32)
        np.concatenate([pts, ring], axis=1).tofile(nus / "samples" / f"k{i}.pcd.bin")
        nus_infos.append({"lidar_path": f"samples/k{i}.pcd.bin", "token": f"t{i}", "sweeps": []})
    with open(nus / "nuscenes_infos_10sweeps_train.pkl", "wb") as f:
        pickle.dump(nus_infos, f)

    (root / "folder").mkdir()
    for i in range(3):
        pts = cloud(rng, 300 + i, 300 + i)
        raw[300 + i] = pts[:, :3]
        pts.tofile(root / "folder" / f"{i:06d}.bin")
    return raw


def source_cfgs(root):
    waymo = {"NAME": "waymo", "_BASE_CONFIG_": "cfgs/dataset_configs/waymo_dataset.yaml",
             "DATA_PATH": str(root / "waymo"), "SAMPLED_INTERVAL": {"train": 1, "test": 1}, "WEIGHT": 1.0}
    nuscenes = {"NAME": "nuscenes", "DATASET": "NuScenesDataset", "DATA_PATH": str(root / "nuscenes"),
                "VERSION": "v1.0-mini", "MAX_SWEEPS": 10, "WEIGHT": 2.0, "SHIFT_COOR": [0.0, 0.0, 0.5],
                "INFO_PATH": {"train": ["nuscenes_infos_10sweeps_train.pkl"],
                              "test": ["nuscenes_infos_10sweeps_train.pkl"]},
                "POINT_FEATURE_ENCODING": {"encoding_type": "absolute_coordinates_encoding",
                                           "used_feature_list": ["x", "y", "z", "intensity", "timestamp"],
                                           "src_feature_list": ["x", "y", "z", "intensity", "timestamp"]},
                "DATA_AUGMENTOR": {"DISABLE_AUG_LIST": [], "AUG_CONFIG_LIST": []}}
    folder = {"NAME": "fleet", "DATASET": "FolderDataset", "DATA_PATH": str(root / "folder"), "WEIGHT": 0.5,
              "POINT_FEATURE_ENCODING": {"encoding_type": "absolute_coordinates_encoding",
                                         "used_feature_list": ["x", "y", "z", "intensity"],
                                         "src_feature_list": ["x", "y", "z", "intensity"]},
              "DATA_AUGMENTOR": {"AUG_CONFIG_LIST": [{"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"]}]}}
    return [waymo, nuscenes, folder]


def combined_cfg(root, shuffle=False):
    cfg = cfg_from_yaml_file(REPO / "cfgs" / "combined" / "bevmae_pretrain_waymo_nuscenes.yaml")
    data = cfg.DATA_CONFIG
    data.POINT_CLOUD_RANGE = list(RANGE)
    data.SOURCES = [EasyDict(s) for s in source_cfgs(root)]
    for step in data.DATA_PROCESSOR:
        if step.NAME == "shuffle_points":
            step.SHUFFLE_ENABLED = EasyDict(train=shuffle, test=shuffle)
    return cfg


def marker_of(raw, points):
    """Which raw frame a processed sample came from (by its point count), and how its xyz relate to the file's:
    'same', 'shifted' (by the nuScenes SHIFT_COOR of 0.5 m) or 'changed' (augmented)."""
    marker = len(points)
    xyz = raw[marker]
    if np.allclose(points, xyz, atol=1e-6):
        return marker, "same"
    if np.allclose(points, xyz + [0, 0, 0.5], atol=1e-6):
        return marker, "shifted"
    return marker, "changed"


def test_weights_sources_features_and_geometry(tmp_path):
    raw = write_sources(tmp_path, np.random.default_rng(0))
    cfg = combined_cfg(tmp_path)
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    assert ds.names == ["waymo", "nuscenes", "fleet"]
    assert list(ds.slots) == [4, 4, 2] and len(ds) == 10  # 4 x 1, 2 x 2, 3 x 0.5 (1.5 rounded up)
    # one geometry and one feature list for the model
    assert ds.point_feature_encoder.num_point_features == 3
    assert list(ds.grid_size) == [64, 64, 40] and ds.voxel_size == [0.1, 0.1, 0.15]
    for source in ds.sources:
        np.testing.assert_array_equal(source.point_cloud_range, np.float32(RANGE))
        assert source.point_feature_encoder.used_feature_list == ["x", "y", "z"]

    for epoch in (0, 1):
        seen = Counter()
        kinds = {}
        for i in range(len(ds)):
            item = ds[(epoch, i)]
            assert item["points"].shape[1] == 3 and item["voxels"].shape[2] == 3 and item["bad_samples"] == []
            marker, how = marker_of(raw, item["points"])
            seen[marker] += 1
            kinds.setdefault(marker // 100, set()).add(how)
            assert item["metadata"]["source"] == {1: "waymo", 2: "nuscenes", 3: "fleet"}[marker // 100]
        assert [seen[m] for m in (100, 101, 102, 103)] == [1, 1, 1, 1]  # Waymo: every frame once
        assert [seen[m] for m in (200, 201)] == [2, 2]                  # nuScenes, WEIGHT 2: twice
        assert sum(seen[m] for m in (300, 301, 302)) == 2 and max(seen[m] for m in (300, 301, 302)) == 1
        # each source's own augmentation: Waymo's rotation / flip / scaling changes xyz; nuScenes has none and is
        # only shifted
        assert kinds[1] == {"changed"} and kinds[2] == {"shifted"}
    a, b = ds[(3, 5)], ds[(3, 5)]
    np.testing.assert_array_equal(a["points"], b["points"])  # repeatable per (epoch, index)

    # a different random half of the folder in other epochs
    halves = {frozenset(marker_of(raw, ds[(e, i)]["points"])[0] for i in (8, 9)) for e in range(8)}
    assert len(halves) > 1

    # evaluation mode: every frame of every source once
    val = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=False)
    assert len(val) == 4 + 2 + 3


def test_the_model_trains_on_a_combined_batch(tmp_path, one_thread):
    write_sources(tmp_path, np.random.default_rng(1))
    cfg = combined_cfg(tmp_path, shuffle=True)
    validate_config(cfg)
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=3, workers=0, seed=5)
    model = build_network(cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    assert model.state_dict()["backbone_3d.conv_input.0.weight"].shape[-1] == 3  # xyz in
    batch = load_data_to_device(next(iter(loader)), "cpu")
    assert batch["voxels"].shape[-1] == 3 and len(batch["metadata"]) == 3
    model.train()
    ret, _, _ = model(batch)
    ret["loss"].backward()
    assert torch.isfinite(ret["loss"]) and ret["loss"].item() > 0


def test_the_shipped_config_builds_on_the_sources_it_names(tmp_path):
    write_sources(tmp_path, np.random.default_rng(2))
    cfg = cfg_from_yaml_file(REPO / "cfgs" / "combined" / "bevmae_pretrain_waymo_nuscenes.yaml")
    validate_config(cfg)
    data = cfg.DATA_CONFIG
    assert data.DATASET == "CombinedDataset" and data.POINT_FEATURE_ENCODING.used_feature_list == ["x", "y", "z"]
    assert [s.NAME for s in data.SOURCES] == ["waymo", "nuscenes"]
    # point the sources at the data written here (keys given next to _BASE_CONFIG_ override the base)
    data.SOURCES[0].update(DATA_PATH=str(tmp_path / "waymo"))
    data.SOURCES[1].update(DATA_PATH=str(tmp_path / "nuscenes"), VERSION="v1.0-mini")
    ds = build_dataset(data, cfg.CLASS_NAMES, training=True)
    assert list(ds.grid_size) == [1504, 1504, 40] and ds.point_feature_encoder.num_point_features == 3
    assert [type(s).__name__ for s in ds.sources] == ["WaymoDataset", "NuScenesDataset"]
    assert ds.sources[0].dataset_cfg.SAMPLED_INTERVAL.train == 5 and len(ds.sources[0]) == 1
    assert ds.sources[1].max_sweeps == 10 and ds.shifts[1] == pytest.approx([0.0, 0.0, 1.8])
    # each source keeps its own augmentation
    rot = {s.dataset_cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST[1].WORLD_ROT_ANGLE[1] for s in ds.sources}
    assert rot == {0.78539816, 0.3925}
    assert len(ds) == 1 + 2 and ds[(0, 2)]["points"].shape[1] == 3


def test_config_errors_name_the_fix(tmp_path):
    write_sources(tmp_path, np.random.default_rng(3))
    cfg = combined_cfg(tmp_path)

    bad = copy.deepcopy(cfg)
    bad.DATA_CONFIG.DATA_AUGMENTOR = EasyDict(AUG_CONFIG_LIST=[{"NAME": "random_world_flip"}])
    with pytest.raises(ConfigError, match="belongs to each source"):
        build_dataset(bad.DATA_CONFIG, cfg.CLASS_NAMES)

    for name in ("LyftDataset", "CombinedDataset"):  # a source is one reader, never a combination
        bad = copy.deepcopy(cfg)
        bad.DATA_CONFIG.SOURCES[2].DATASET = name
        with pytest.raises(ConfigError, match="SOURCES\\[2\\].DATASET"):
            build_dataset(bad.DATA_CONFIG, cfg.CLASS_NAMES)

    bad = copy.deepcopy(cfg)
    bad.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list = ["x", "y", "z", "elongation"]
    bad.DATA_CONFIG.POINT_FEATURE_ENCODING.src_feature_list = ["x", "y", "z", "elongation"]
    with pytest.raises(ValueError, match="elongation"):  # nuScenes and the folder have no elongation
        build_dataset(bad.DATA_CONFIG, cfg.CLASS_NAMES)

    bad = copy.deepcopy(cfg)
    bad.DATA_CONFIG.SOURCES[0].WEIGHT = -1
    with pytest.raises(ConfigError, match="WEIGHT"):
        build_dataset(bad.DATA_CONFIG, cfg.CLASS_NAMES)


def test_each_source_reads_with_the_samples_own_context(tmp_path, monkeypatch):
    write_sources(tmp_path, np.random.default_rng(4))
    cfg = combined_cfg(tmp_path)
    ds = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    ds.seed = 7
    source, seen = ds.sources[1], []
    read = source.get_sample
    monkeypatch.setattr(source, "get_sample", lambda frame, context: seen.append(context) or read(frame, context))
    ds[(3, 5)]  # sample 5 of the epoch is one of the nuScenes slots (4 to 7)
    assert seen == [SampleContext(7, 3, 5, source=True)]
    # the draws runs have always made: a source's sweeps from (seed, epoch, combined index, 103), a reader's own
    # from 101, a replacement from (..., 3, attempt)
    assert seen[0].rng(STREAM_SWEEPS).random() == np.random.default_rng([7, 3, 5, 103]).random()
    assert SampleContext(7, 3, 5).rng(STREAM_SWEEPS).random() == np.random.default_rng([7, 3, 5, 101]).random()
    assert SampleContext(7, 3, 5).rng(STREAM_REPLACE, 2).random() == np.random.default_rng([7, 3, 5, 3, 2]).random()
    assert SampleContext(7, 3, 5).key == make_rng_key(7, 3, 5)
    assert (STREAM_AUGMENT, STREAM_SHUFFLE, STREAM_MASK, STREAM_REPLACE) == (0, 1, 2, 3)
    assert (STREAM_SWEEPS, STREAM_SOURCES, STREAM_SOURCE_SWEEPS) == (101, 102, 103)
