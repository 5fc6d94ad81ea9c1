"""Folders of scans as users have them: any column count (DATA_CONFIG.COLUMNS), checked before anything is written.

Every failure case runs tools/train.py's command line (in this process) and asserts the one line it ends with, that
no traceback is printed and that the output folder was never created.
"""
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from easydict import EasyDict

from conftest import REPO, train_in_process
from pcdet_bevmae.config import ConfigError, cfg_from_list, cfg_from_yaml_file
from pcdet_bevmae.datasets.preflight import DataError, check_data, scan_channels
from pcdet_bevmae.schema import apply_columns, parse_columns, validate_config

WAYMO = REPO / "cfgs" / "waymo" / "bevmae_pretrain.yaml"
DEMO = REPO / "cfgs" / "demo" / "bevmae_demo.yaml"
SMALL_RANGE = "[-12.8,-12.8,-2,12.8,12.8,4]"


def hand_scan(seed, columns, n=3001):
    """A scan in firing order: 8 beams sweeping a full turn each (radius 3-10 m, z in [-1.5, 2]), then columns-3
    further values in [0, 1]."""
    rng = np.random.default_rng(seed)
    beam = np.arange(n) * 8 // n
    azimuth = (np.arange(n) % -(-n // 8)) * 2 * np.pi / -(-n // 8)
    radius = 3.0 + beam
    xy = np.stack([radius * np.cos(azimuth), radius * np.sin(azimuth)], axis=1)
    z = (-1.5 + 0.5 * beam)[:, None]
    rest = rng.uniform(0, 1, (n, columns - 3))
    return np.concatenate([xy, z, rest], axis=1).astype(np.float32)


def write_scans(folder, columns, fmt="npy", count=3, start=0, n=3001):
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(start, start + count):
        points = hand_scan(i, columns, n=n)
        if fmt == "npy":
            np.save(folder / f"{i:06d}.npy", points)
        else:
            points.tofile(folder / f"{i:06d}.bin")
    return folder


def train(cfg, out, data, *sets, epochs=1):
    return train_in_process(["--cfg_file", cfg, "--workers", "0", "--epochs", epochs, "--output_dir", out,
                             "--no_progress", "--batch_size", "2", "--set", "DATA_CONFIG.DATASET", "FolderDataset",
                             "DATA_CONFIG.DATA_PATH", data, "DATA_CONFIG.SAMPLED_INTERVAL.train", "1",
                             "DATA_CONFIG.POINT_CLOUD_RANGE", SMALL_RANGE, *sets])


def refused(proc, out):
    """The one line a refused run ends with; asserts nothing ran and nothing was written."""
    assert proc.returncode != 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr[-3000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Start training" not in proc.stdout
    assert not Path(out).exists()
    return lines[0]


# ------------------------------------------------------------------------------------------ through train.py

def test_four_column_folder_with_a_five_feature_config_stops_naming_the_fix(tmp_path):
    data = write_scans(tmp_path / "scans", columns=4)
    line = refused(train(WAYMO, tmp_path / "run", data), tmp_path / "run")
    assert "000000.npy has 4 channels, the config expects 5 columns" in line
    assert "--set DATA_CONFIG.COLUMNS x,y,z,intensity" in line


def test_four_column_bin_folder_is_read_from_the_file_sizes(tmp_path):
    data = write_scans(tmp_path / "scans", columns=4, fmt="bin")
    line = refused(train(WAYMO, tmp_path / "run", data), tmp_path / "run")
    # 3001 rows x 4 = 12004 float32 values: a multiple of 4, not of 3, 5, 6, 7 or 8
    assert "000000.bin has 4 channels (12004 float32 values), the config expects 5 columns" in line
    assert "DATA_CONFIG.COLUMNS x,y,z,intensity" in line


def test_four_column_bin_whose_size_also_fits_five_is_read_from_its_values(tmp_path):
    data = write_scans(tmp_path / "scans", columns=4, fmt="bin", n=3000)  # 12000 values: 3000 x 4 or 2400 x 5
    line = refused(train(WAYMO, tmp_path / "run", data), tmp_path / "run")
    assert "000000.bin has 4 channels by its values (12000 float32 values: they also divide into 5 columns" in line
    assert "the config expects 5 columns" in line and "DATA_CONFIG.COLUMNS x,y,z,intensity" in line


def test_mixed_folder_names_the_odd_file(tmp_path):
    data = write_scans(tmp_path / "scans", columns=4, count=3)
    write_scans(data, columns=5, count=1, start=3)  # 000003.npy: 5 columns
    line = refused(train(WAYMO, tmp_path / "run", data, "DATA_CONFIG.COLUMNS", "x,y,z,intensity"), tmp_path / "run")
    assert "000003.npy has 5 channels, the config expects 4 columns ['x', 'y', 'z', 'intensity']" in line
    assert "move 000003.npy" in line and "3 with 4, 1 with 5 channels" in line


def test_src_feature_list_alone_says_to_use_columns(tmp_path):
    data = write_scans(tmp_path / "scans", columns=4)
    line = refused(train(WAYMO, tmp_path / "run", data, "DATA_CONFIG.POINT_FEATURE_ENCODING.src_feature_list",
                         "x,y,z,intensity"), tmp_path / "run")
    assert "used features ['elongation'] are not among the columns ['x', 'y', 'z', 'intensity']" in line
    assert "DATA_CONFIG.COLUMNS" in line


@pytest.mark.parametrize("case", ["missing", "file", "empty", "unknown_dataset", "bad_columns"])
def test_data_path_errors_are_one_line(tmp_path, case):
    data = tmp_path / "scans"
    sets = []
    if case == "file":
        data.write_text("not a folder")
    elif case == "empty":
        (data / "sub").mkdir(parents=True)
        (data / "sub" / "notes.txt").write_text("no scans here")
    elif case == "unknown_dataset":
        write_scans(data, columns=5)
        sets = ["DATA_CONFIG.DATASET", "FolderDatset"]
    elif case == "bad_columns":
        write_scans(data, columns=4)
        sets = ["DATA_CONFIG.COLUMNS", "x,y,intensity,ring"]
    line = refused(train(WAYMO, tmp_path / "run", data, *sets), tmp_path / "run")
    expected = {"missing": f"DATA_CONFIG.DATA_PATH {data} does not exist",
                "file": f"DATA_CONFIG.DATA_PATH {data} is a file, not a folder",
                "empty": f"DATA_CONFIG.DATA_PATH {data} holds no .bin or .npy files (searched recursively)",
                "unknown_dataset": "DATA_CONFIG.DATASET = 'FolderDatset': pcdet_bevmae reads",
                "bad_columns": "no ['z'] column"}[case]
    assert expected in line


def test_four_column_folder_trains_a_four_channel_encoder_with_columns(tmp_path):
    data = write_scans(tmp_path / "scans", columns=4, count=4)
    out = tmp_path / "run"
    proc = train(DEMO, out, data, "DATA_CONFIG.COLUMNS", "x,y,z,intensity")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "columns ['x', 'y', 'z', 'intensity'], encoder features ['x', 'y', 'z', 'intensity']" in proc.stdout
    state = torch.load(out / "ckpt" / "checkpoint_epoch_1.pth", map_location="cpu", weights_only=True)
    assert tuple(state["model_state"]["backbone_3d.conv_input.0.weight"].shape) == (16, 3, 3, 3, 4)
    assert tuple(state["model_state"]["vfe.bevmae_token.weight"].shape)[-1] == 4

    # check_transfer against a 5-feature detector names the first layer, the features (stored in the checkpoint) and
    # the export that fits it
    from pcdet_bevmae.transfer import check_transfer

    detector = tmp_path / "centerpoint5.yaml"
    features = ["x", "y", "z", "intensity", "elongation"]
    detector.write_text(yaml.safe_dump({
        "CLASS_NAMES": ["car"], "DATA_CONFIG": {
            "POINT_CLOUD_RANGE": [-75.2, -75.2, -2, 75.2, 75.2, 4],
            "POINT_FEATURE_ENCODING": {"encoding_type": "absolute_coordinates_encoding", "used_feature_list": features,
                                       "src_feature_list": features},
            "DATA_PROCESSOR": [{"NAME": "transform_points_to_voxels", "VOXEL_SIZE": [0.1, 0.1, 0.15],
                                "MAX_POINTS_PER_VOXEL": 5, "MAX_NUMBER_OF_VOXELS": {"train": 10, "test": 10}}]},
        "MODEL": {"NAME": "CenterPoint", "VFE": {"NAME": "MeanVFE"}, "BACKBONE_3D": {"NAME": "VoxelResBackBone8x"},
                  "MAP_TO_BEV": {"NAME": "HeightCompression", "NUM_BEV_FEATURES": 256}}}))
    lines = []
    ckpt = out / "ckpt" / "checkpoint_epoch_1.pth"
    assert check_transfer(ckpt, detector, builder="project", out=lines.append) == 1
    text = "\n".join(lines)
    assert "the checkpoint was pre-trained on 4 ['x', 'y', 'z', 'intensity']" in text
    assert f"--ckpt {ckpt} --out backbone_5ch.pth --keep_features x,y,z,intensity,elongation --zero_new_features" in text


# ------------------------------------------------------------------------------------------ every shipped config

SHIPPED = {  # pre-training config -> the features a 4-column (x, y, z, intensity) folder leaves, by hand
    "cfgs/waymo/bevmae_pretrain.yaml": ["x", "y", "z", "intensity"],
    "cfgs/waymo/bevmae_pretrain_voxelnet.yaml": ["x", "y", "z", "intensity"],
    "cfgs/waymo/ablations/masking_voxel.yaml": ["x", "y", "z", "intensity"],
    "cfgs/nuscenes/bevmae_transfusion_lidar.yaml": ["x", "y", "z", "intensity"],
    "cfgs/nuscenes/bevmae_cbgs_voxel0075_res3d_centerpoint.yaml": ["x", "y", "z", "intensity"],
    "cfgs/nuscenes/bevmae_cbgs_voxel01_res3d_centerpoint.yaml": ["x", "y", "z", "intensity"],
    "cfgs/combined/bevmae_pretrain_waymo_nuscenes.yaml": ["x", "y", "z"],
    "cfgs/demo/bevmae_demo.yaml": ["x", "y", "z", "intensity"],
    "cfgs/folder/bevmae_pretrain.yaml": ["x", "y", "z", "intensity"],
}


@pytest.mark.parametrize("cfg_rel", list(SHIPPED))
def test_columns_work_with_every_shipped_pretraining_config(tmp_path, cfg_rel):
    data = write_scans(tmp_path / "scans", columns=4, count=2)
    cfg = cfg_from_yaml_file(REPO / cfg_rel)
    cfg_from_list(["DATA_CONFIG.DATASET", "FolderDataset", "DATA_CONFIG.DATA_PATH", str(data),
                   "DATA_CONFIG.COLUMNS", "x,y,z,intensity", "DATA_CONFIG.POINT_CLOUD_RANGE", SMALL_RANGE], cfg)
    validate_config(cfg)
    assert list(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list) == SHIPPED[cfg_rel]
    dataset = check_data(cfg.DATA_CONFIG, root_dir=REPO)
    sample = dataset[0]
    assert sample["voxels"].shape[-1] == len(SHIPPED[cfg_rel])
    # the points' 4th column is the file's 4th column (intensity), unchanged by the pipeline's crop and shuffle
    if len(SHIPPED[cfg_rel]) == 4:
        written = hand_scan(0, 4) if sample["frame_id"] == "000000.npy" else hand_scan(1, 4)
        assert np.isin(sample["points"][:, 3], written[:, 3]).all()


def test_the_five_column_config_still_reads_five_column_folders(tmp_path):
    data = write_scans(tmp_path / "scans", columns=5, count=2)
    cfg = cfg_from_yaml_file(WAYMO)
    cfg_from_list(["DATA_CONFIG.DATASET", "FolderDataset", "DATA_CONFIG.DATA_PATH", str(data)], cfg)
    validate_config(cfg)
    assert check_data(cfg.DATA_CONFIG).num_columns == 5


# ------------------------------------------------------------------------------------------ pieces

def test_parse_columns():
    assert parse_columns("x,y,z,intensity") == ["x", "y", "z", "intensity"]
    assert parse_columns("[x, y, z, 'ring']") == ["x", "y", "z", "ring"]
    assert parse_columns(["intensity", "x", "y", "z"]) == ["intensity", "x", "y", "z"]
    for bad, match in (("x,y,z,x", "named twice"), ("x,y", "no \\['z'\\] column"), ("", "name the files"),
                       (4, "the names")):
        with pytest.raises(ConfigError, match=match):
            parse_columns(bad)


def test_columns_only_for_folders_and_only_known_keys_can_be_added():
    cfg = cfg_from_yaml_file(WAYMO)
    cfg_from_list(["DATA_CONFIG.COLUMNS", "x,y,z,intensity"], cfg)
    with pytest.raises(ConfigError, match="COLUMNS is for folders of scans"):
        apply_columns(cfg.DATA_CONFIG)
    with pytest.raises(ConfigError, match="no such key"):
        cfg_from_list(["DATA_CONFIG.COLUMN", "x,y,z"], cfg)
    combined = cfg_from_yaml_file(REPO / "cfgs" / "combined" / "bevmae_pretrain_waymo_nuscenes.yaml")
    cfg_from_list(["DATA_CONFIG.COLUMNS", "x,y,z,intensity"], combined)
    with pytest.raises(ConfigError, match=r"give COLUMNS to the folder source \(DATA_CONFIG.SOURCES\[i\].COLUMNS\)"):
        validate_config(combined)


def test_columns_in_another_order_pick_the_right_values(tmp_path):
    """A file written intensity, x, y, z: the encoder still sees x, y, z, intensity."""
    folder = tmp_path / "scans"
    folder.mkdir()
    points = hand_scan(0, 4)
    np.save(folder / "a.npy", points[:, [3, 0, 1, 2]])
    cfg = cfg_from_yaml_file(DEMO)
    cfg_from_list(["DATA_CONFIG.DATASET", "FolderDataset", "DATA_CONFIG.DATA_PATH", str(folder),
                   "DATA_CONFIG.COLUMNS", "intensity,x,y,z"], cfg)
    cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST = []
    validate_config(cfg)
    dataset = check_data(cfg.DATA_CONFIG)
    read = dataset.point_feature_encoder.forward({"points": dataset.get_sample(0)["points"]})["points"]
    np.testing.assert_array_equal(read, points)


def test_scan_channels_of_headers_and_sizes(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros((7, 6), np.float32))
    np.save(tmp_path / "flat.npy", np.zeros(12, np.float32))
    np.zeros(35, np.float32).tofile(tmp_path / "b.bin")  # 35 floats: 5 or 7 columns
    (tmp_path / "damaged.bin").write_bytes(b"\x00" * 13)
    (tmp_path / "damaged.npy").write_bytes(b"not a numpy file")
    assert scan_channels(tmp_path / "a.npy", 6) == (6, None)
    assert scan_channels(tmp_path / "a.npy", 4) == (6, "has 6 channels")
    assert scan_channels(tmp_path / "flat.npy", 4)[0] == -1
    assert scan_channels(tmp_path / "b.bin", 5) == (5, None)
    assert scan_channels(tmp_path / "b.bin", 4) == (5, "has 5 channels (35 float32 values; they also divide into "
                                                       "7 columns)")
    assert scan_channels(tmp_path / "damaged.bin", 4) == (None, None)  # left to training's bad-sample handling
    assert scan_channels(tmp_path / "damaged.npy", 4) == (None, None)


def test_unreadable_data_path(tmp_path, monkeypatch):
    data = write_scans(tmp_path / "scans", columns=5, count=1)
    cfg = cfg_from_yaml_file(WAYMO)
    cfg_from_list(["DATA_CONFIG.DATASET", "FolderDataset", "DATA_CONFIG.DATA_PATH", str(data)], cfg)
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == data else real_access(p, mode))
    with pytest.raises(DataError, match="cannot be read"):
        check_data(cfg.DATA_CONFIG)


def test_scans_outside_the_range_stop_at_the_start(tmp_path):
    folder = tmp_path / "scans"
    folder.mkdir()
    np.save(folder / "mm.npy", hand_scan(0, 5) * 1000)  # millimetres: nothing inside +-12.8 m x [-2, 4]
    cfg = cfg_from_yaml_file(DEMO)
    cfg_from_list(["DATA_CONFIG.DATASET", "FolderDataset", "DATA_CONFIG.DATA_PATH", str(folder),
                   "DATA_CONFIG.POINT_CLOUD_RANGE", SMALL_RANGE], cfg)
    with pytest.raises(DataError, match="mm.npy: no points inside POINT_CLOUD_RANGE"):
        check_data(cfg.DATA_CONFIG)


def test_a_folder_source_of_a_combined_dataset_takes_columns(tmp_path):
    data = write_scans(tmp_path / "scans", columns=4, count=2)
    cfg = cfg_from_yaml_file(REPO / "cfgs" / "combined" / "bevmae_pretrain_waymo_nuscenes.yaml")
    cfg.DATA_CONFIG.POINT_CLOUD_RANGE = [-12.8, -12.8, -2, 12.8, 12.8, 4]
    cfg.DATA_CONFIG.SOURCES = [EasyDict(DATASET="FolderDataset", DATA_PATH=str(data), COLUMNS="x,y,z,intensity")]
    validate_config(cfg)
    assert check_data(cfg.DATA_CONFIG)[0]["voxels"].shape[-1] == 3
    cfg.DATA_CONFIG.SOURCES = [EasyDict(DATASET="FolderDataset", DATA_PATH=str(data), COLUMNS="x,y,z,i,ring")]
    with pytest.raises(DataError, match=r"SOURCES\[0\].DATA_PATH .*000000.npy has 4 channels, the config expects 5 .*"
                                         r"with DATA_CONFIG.SOURCES\[0\].COLUMNS: \[x,y,z,i\]"):
        check_data(cfg.DATA_CONFIG)


def test_the_generic_four_column_config_fits_the_encoder_and_trains(tmp_path):
    """cfgs/folder/bevmae_pretrain.yaml: +-75.2 m, z -5..3, 0.1 x 0.1 x 0.2 m -> 1504 x 1504 x 40 voxels (by hand:
    150.4 / 0.1, 8 / 0.2), 188 x 188 BEV cells of 0.8 m; one epoch at that geometry on 4-column scans."""
    from pcdet_bevmae.geometry import grid_of

    cfg = validate_config(cfg_from_yaml_file(REPO / "cfgs" / "folder" / "bevmae_pretrain.yaml"))
    data = cfg.DATA_CONFIG
    _, voxel, grid = grid_of(data)
    assert list(map(int, grid)) == [1504, 1504, 40] and all(int(g) % 8 == 0 for g in grid[:2])
    np.testing.assert_allclose(voxel, [0.1, 0.1, 0.2])
    assert list(data.COLUMNS) == ["x", "y", "z", "intensity"]
    assert list(data.POINT_FEATURE_ENCODING.used_feature_list) == ["x", "y", "z", "intensity"]
    masking = next(s for s in data.DATA_PROCESSOR if s.NAME == "bev_mae_masking")
    assert list(masking.CELL_SIZE) == [0.8, 0.8]

    scans = write_scans(tmp_path / "scans", columns=4, count=2)
    out = tmp_path / "run"
    proc = train_in_process(["--cfg_file", REPO / "cfgs" / "folder" / "bevmae_pretrain.yaml", "--workers", "0",
                             "--epochs", "1", "--batch_size", "1", "--output_dir", out, "--no_progress", "--set",
                             "DATA_CONFIG.DATA_PATH", scans])
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "mean loss" in proc.stdout and (out / "ckpt" / "checkpoint_epoch_1.pth").is_file()


def test_a_bin_that_fits_several_other_counts_is_named_by_its_values(tmp_path):
    """3004 rows x 5 = 15020 values: 4 or 5 columns by size (not the 6 expected); the ordered values say 5."""
    hand_scan(0, 5, n=3004).tofile(tmp_path / "five.bin")
    assert scan_channels(tmp_path / "five.bin", 6, resolve=True) == (
        5, "has 5 channels (15020 float32 values; they also divide into 4 columns)")
    assert scan_channels(tmp_path / "five.bin", 6, resolve=False)[0] == 4  # by size alone: 4 before 5
