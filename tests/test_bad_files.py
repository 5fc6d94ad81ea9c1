"""Bad files get one line naming the file and the fix: a truncated Waymo or nuScenes info pkl, a YAML that does
not parse or is not a mapping. The Waymo converter redoes a sequence whose pkl is half-written or whose .npy is
missing."""
import pickle

import numpy as np
import pytest

from pcdet_bevmae.config import ConfigError, cfg_from_yaml_file
from pcdet_bevmae.datasets import build_dataset
from pcdet_bevmae.datasets.waymo_convert import convert_tfrecords
from pcdet_bevmae.demo import write_waymo_processed
from test_nuscenes import VERSION, hand_infos, nuscenes_cfg
from test_waymo_convert import TAG, write_raw


def truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def one_line_error(excinfo):
    message = str(excinfo.value)
    assert "\n" not in message, message
    return message


def test_a_truncated_waymo_info_pkl(tmp_path, tiny_cfg):
    write_waymo_processed(tmp_path, 1, 2, seed=0, num_beams=8, azimuth_steps=64, progress=False)
    pkl = next((tmp_path / TAG).glob("*/*.pkl"))
    truncate(pkl)
    cfg = tiny_cfg()
    cfg.DATA_CONFIG.DATA_PATH = str(tmp_path)
    with pytest.raises(ValueError) as excinfo:
        build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    message = one_line_error(excinfo)
    assert str(pkl) in message and "create_infos.py waymo" in message


def test_a_truncated_nuscenes_info_pkl(tmp_path):
    hand_infos(tmp_path)
    cfg = nuscenes_cfg(tmp_path)
    pkl = tmp_path / VERSION / cfg.DATA_CONFIG.INFO_PATH.train[0]
    assert pkl.is_file()
    truncate(pkl)
    with pytest.raises(ValueError) as excinfo:
        build_dataset(cfg.DATA_CONFIG, ["car"], training=True)
    message = one_line_error(excinfo)
    assert str(pkl) in message and "create_infos.py nuscenes" in message


@pytest.mark.parametrize("text,expect", [("DATA_CONFIG: {DATASET: [a, b\n", "not valid YAML at line"),
                                         ("key: value\n  - broken: [\n", "not valid YAML at line"),
                                         ("- just\n- a list\n", "must be a mapping"),
                                         ("42\n", "must be a mapping")])
def test_a_yaml_that_does_not_parse_or_is_not_a_mapping(tmp_path, text, expect):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as excinfo:
        cfg_from_yaml_file(path)
    message = one_line_error(excinfo)
    assert str(path) in message and expect in message


@pytest.mark.parametrize("damage", ["half-written pkl", "missing npy"])
def test_the_converter_redoes_a_damaged_sequence(tmp_path, damage):
    raw, out = tmp_path / "raw", tmp_path / "waymo"
    write_raw(raw)
    assert convert_tfrecords(raw, out, workers=1, progress=False, log=None)["converted"] == 2
    seq = out / TAG / "segment-aaa_with_camera_labels"
    pkl = seq / "segment-aaa_with_camera_labels.pkl"
    want_infos, want_points = pickle.loads(pkl.read_bytes()), np.load(seq / "0001.npy")
    if damage == "half-written pkl":
        truncate(pkl)
    else:
        (seq / "0001.npy").unlink()
    summary = convert_tfrecords(raw, out, workers=1, progress=False, log=None)
    assert (summary["converted"], summary["skipped"], summary["frames"]) == (1, 1, 2)
    got_infos = pickle.loads(pkl.read_bytes())
    assert [i["frame_id"] for i in got_infos] == [i["frame_id"] for i in want_infos]
    np.testing.assert_array_equal(np.load(seq / "0001.npy"), want_points)
