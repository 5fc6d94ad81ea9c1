"""Config loading (`_BASE_CONFIG_`), `--set`, and the BEV-MAE validation rules."""
import copy
import re

import numpy as np
import pytest
import yaml
from easydict import EasyDict

from conftest import REPO, make_tiny_cfg
from pcdet_bevmae.config import ConfigError, cfg_from_list, cfg_from_yaml_file
from pcdet_bevmae.schema import validate_config


def write_yaml(path, content):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(content, sort_keys=False))
    return path


# ---------------------------------------------------------------------------------------------- _BASE_CONFIG_

def test_base_merge_dicts_merge_and_lists_replace(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_yaml(tmp_path / "base.yaml", {
        "A": {"x": 1, "y": [1, 2, 3], "z": {"p": 1, "q": 2}, "keep": "base"},
        "L": [{"NAME": "a", "V": 1}, {"NAME": "b", "V": 2}],
        "S": "base",
    })
    child = write_yaml(tmp_path / "child.yaml", {
        "_BASE_CONFIG_": "base.yaml",
        "A": {"y": [9], "z": {"q": 5, "r": 6}},
        "L": [{"NAME": "c"}],
        "S": "child",
        "NEW": 3,
    })
    cfg = cfg_from_yaml_file(child)
    assert isinstance(cfg, EasyDict) and isinstance(cfg.A.z, EasyDict)
    assert cfg.A.x == 1 and cfg.A.keep == "base"
    assert cfg.A.y == [9]                                  # list replaced, not merged or appended
    assert dict(cfg.A.z) == {"p": 1, "q": 5, "r": 6}       # nested dicts merge key by key
    assert cfg.L == [{"NAME": "c"}]                        # a list of dicts is replaced wholesale too
    assert cfg.S == "child" and cfg.NEW == 3


def test_nested_base_config_at_a_sub_level(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_yaml(tmp_path / "data.yaml", {"RANGE": [0, 0, 0, 1, 1, 1], "STEPS": [1, 2], "X": {"a": 1, "b": 2}})
    child = write_yaml(tmp_path / "model.yaml", {
        "DATA_CONFIG": {"_BASE_CONFIG_": "data.yaml", "STEPS": [3], "X": {"b": 20}},
        "MODEL": {"NAME": "m"},
    })
    cfg = cfg_from_yaml_file(child)
    assert cfg.DATA_CONFIG.RANGE == [0, 0, 0, 1, 1, 1]
    assert cfg.DATA_CONFIG.STEPS == [3]
    assert dict(cfg.DATA_CONFIG.X) == {"a": 1, "b": 20}
    assert cfg.MODEL.NAME == "m" and "RANGE" not in cfg


def test_base_resolution_order_file_then_folders_above_then_cwd(tmp_path, monkeypatch):
    """The folders above the file come before the CWD: a stock OpenPCDet config run from this repo's root must
    find OpenPCDet's cfgs/dataset_configs, not this repo's files of the same name."""
    project = tmp_path / "project"
    child = write_yaml(project / "cfgs" / "group" / "child.yaml", {"_BASE_CONFIG_": "base.yaml", "OWN": 1})
    next_to_file = write_yaml(project / "cfgs" / "group" / "base.yaml", {"WHERE": "next to the file"})
    in_cwd = write_yaml(tmp_path / "cwd" / "base.yaml", {"WHERE": "cwd"})
    write_yaml(project / "base.yaml", {"WHERE": "folder above"})
    monkeypatch.chdir(tmp_path / "cwd")

    assert cfg_from_yaml_file(child).WHERE == "next to the file"
    next_to_file.unlink()
    assert cfg_from_yaml_file(child).WHERE == "folder above"  # the folders above before the CWD
    (project / "base.yaml").unlink()
    assert cfg_from_yaml_file(child).WHERE == "cwd"
    in_cwd.unlink()
    with pytest.raises(ConfigError, match="base.yaml"):
        cfg_from_yaml_file(child)


def test_base_of_a_base_is_relative_to_that_base(tmp_path, monkeypatch):
    write_yaml(tmp_path / "common" / "inner.yaml", {"INNER": "found", "V": 1})
    write_yaml(tmp_path / "common" / "mid.yaml", {"_BASE_CONFIG_": "inner.yaml", "V": 2})
    child = write_yaml(tmp_path / "exp" / "child.yaml", {"_BASE_CONFIG_": "../common/mid.yaml", "V": 3})
    write_yaml(tmp_path / "exp" / "inner.yaml", {"INNER": "wrong: next to the child"})
    monkeypatch.chdir(tmp_path / "exp")
    cfg = cfg_from_yaml_file(child)
    assert cfg.INNER == "found" and cfg.V == 3


def test_repo_style_base_path_from_a_sub_folder(tmp_path, monkeypatch):
    """`cfgs/x.yaml` written relative to the project root resolves when running from tools/ as well."""
    write_yaml(tmp_path / "cfgs" / "dataset_configs" / "d.yaml", {"D": 1})
    child = write_yaml(tmp_path / "cfgs" / "m" / "c.yaml", {"DATA_CONFIG": {"_BASE_CONFIG_":
                                                                             "cfgs/dataset_configs/d.yaml"}})
    (tmp_path / "tools").mkdir()
    for cwd, path in ((tmp_path, "cfgs/m/c.yaml"), (tmp_path / "tools", "../cfgs/m/c.yaml")):
        monkeypatch.chdir(cwd)
        assert cfg_from_yaml_file(path).DATA_CONFIG.D == 1
    assert child.is_file()


# ---------------------------------------------------------------------------------------------- shipped cfgs

def load_from(cwd, path, monkeypatch):
    monkeypatch.chdir(cwd)
    return cfg_from_yaml_file(path)


def _to_builtin(obj):
    if isinstance(obj, dict):
        return {k: _to_builtin(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_builtin(v) for v in obj]
    return obj


@pytest.mark.parametrize("name", ["bevmae_pretrain", "bevmae_pretrain_voxelnet"])
def test_shipped_cfgs_load_from_repo_root_and_tools(name, monkeypatch):
    from_root = load_from(REPO, f"cfgs/waymo/{name}.yaml", monkeypatch)
    from_tools = load_from(REPO / "tools", f"../cfgs/waymo/{name}.yaml", monkeypatch)
    a, b = _to_builtin(from_root), _to_builtin(from_tools)
    a.pop("_BASE_CONFIG_", None), b.pop("_BASE_CONFIG_", None)
    for d in (a, b):
        d["DATA_CONFIG"].pop("_BASE_CONFIG_", None)
    assert a == b
    validate_config(from_root)
    validate_config(from_tools)


def test_waymo_cfg_values_match_openpcdet_and_the_recipe(monkeypatch):
    cfg = load_from(REPO / "tools", "../cfgs/waymo/bevmae_pretrain.yaml", monkeypatch)
    data = cfg.DATA_CONFIG
    assert data.DATASET == "WaymoDataset"
    assert data.POINT_CLOUD_RANGE == [-75.2, -75.2, -2, 75.2, 75.2, 4]
    assert data.POINT_FEATURE_ENCODING.encoding_type == "absolute_coordinates_encoding"
    assert data.POINT_FEATURE_ENCODING.used_feature_list == ["x", "y", "z", "intensity", "elongation"]
    assert data.SAMPLED_INTERVAL.train == 5
    steps = {s.NAME: s for s in data.DATA_PROCESSOR}
    names = [s.NAME for s in data.DATA_PROCESSOR]
    assert names.index("transform_points_to_voxels") < names.index("bev_mae_masking")
    vox = steps["transform_points_to_voxels"]
    assert vox.VOXEL_SIZE == [0.1, 0.1, 0.15]
    assert vox.MAX_POINTS_PER_VOXEL == 5
    assert vox.MAX_NUMBER_OF_VOXELS.train == 150000 and vox.MAX_NUMBER_OF_VOXELS.test == 150000
    grid = np.round((np.array(data.POINT_CLOUD_RANGE[3:]) - data.POINT_CLOUD_RANGE[:3]) / vox.VOXEL_SIZE)
    assert grid.tolist() == [1504, 1504, 40]
    mask = steps["bev_mae_masking"]
    assert mask.MASK_RATIO == 0.7 and mask.BEV_STRIDE == 8
    assert mask.COORD_TARGET == "isotropic" and mask.DENSITY_TARGET == "occupied_volume"

    aug = data.DATA_AUGMENTOR
    assert "gt_sampling" in aug.DISABLE_AUG_LIST
    augs = {a.NAME: a for a in aug.AUG_CONFIG_LIST}
    assert augs["random_world_flip"].ALONG_AXIS_LIST == ["x", "y"]
    assert augs["random_world_rotation"].WORLD_ROT_ANGLE == pytest.approx([-np.pi / 4, np.pi / 4])
    assert augs["random_world_scaling"].WORLD_SCALE_RANGE == [0.95, 1.05]

    model = cfg.MODEL
    assert model.NAME == "BEVMAE"
    assert model.BACKBONE_3D.NAME == "VoxelResBackBone8x" and model.BACKBONE_3D.get("USE_BIAS") in (None, True)
    assert model.MAP_TO_BEV.NAME == "HeightCompression" and model.MAP_TO_BEV.NUM_BEV_FEATURES == 256
    assert model.VFE.POINT_TOKEN is True
    assert model.DECODER.TYPE == "conv3x3" and model.DECODER.NUM_PRED_POINTS == 20

    opt = cfg.OPTIMIZATION
    assert opt.OPTIMIZER == "adam_onecycle"
    assert opt.LR == pytest.approx(3e-4) and opt.WEIGHT_DECAY == pytest.approx(0.01)
    assert opt.MOMS == [0.95, 0.85] and opt.PCT_START == 0.4 and opt.DIV_FACTOR == 10
    assert opt.GRAD_NORM_CLIP == 10 and opt.BATCH_SIZE_PER_GPU == 4 and opt.NUM_EPOCHS == 20


def test_voxelnet_cfg_differs_only_in_the_encoder(monkeypatch):
    res = _to_builtin(load_from(REPO, "cfgs/waymo/bevmae_pretrain.yaml", monkeypatch))
    plain_cfg = _to_builtin(load_from(REPO, "cfgs/waymo/bevmae_pretrain_voxelnet.yaml", monkeypatch))
    assert plain_cfg["MODEL"]["BACKBONE_3D"]["NAME"] == "VoxelBackBone8x"
    assert res["MODEL"]["BACKBONE_3D"]["NAME"] == "VoxelResBackBone8x"
    for d in (res, plain_cfg):
        d.pop("_BASE_CONFIG_", None)
        d["MODEL"]["BACKBONE_3D"].pop("NAME")
    assert plain_cfg == res


# ---------------------------------------------------------------------------------------------- --set

def small_cfg():
    return EasyDict({
        "OPTIMIZATION": {"LR": 0.003, "MOMS": [0.95, 0.85], "BATCH_SIZE_PER_GPU": 4},
        "MODEL": {"VFE": {"POINT_TOKEN": True}, "DECODER": {"TYPE": "conv3x3", "NUM_PRED_POINTS": 20}},
        "DATA_CONFIG": {"POINT_CLOUD_RANGE": [-75.2, -75.2, -2, 75.2, 75.2, 4],
                        "SAMPLED_INTERVAL": {"train": 5, "test": 1}},
    })


def test_cfg_from_list_dotted_keys_and_literals():
    cfg = small_cfg()
    cfg_from_list(["OPTIMIZATION.LR", "0.01", "MODEL.DECODER.NUM_PRED_POINTS", "10",
                   "MODEL.VFE.POINT_TOKEN", "False", "MODEL.DECODER.TYPE", "resblock",
                   "OPTIMIZATION.BATCH_SIZE_PER_GPU", "2"], cfg)
    assert cfg.OPTIMIZATION.LR == 0.01 and isinstance(cfg.OPTIMIZATION.LR, float)
    assert cfg.MODEL.DECODER.NUM_PRED_POINTS == 10 and type(cfg.MODEL.DECODER.NUM_PRED_POINTS) is int
    assert cfg.MODEL.VFE.POINT_TOKEN is False
    assert cfg.MODEL.DECODER.TYPE == "resblock"
    assert cfg.OPTIMIZATION.BATCH_SIZE_PER_GPU == 2
    # untouched siblings stay
    assert cfg.OPTIMIZATION.MOMS == [0.95, 0.85] and cfg.DATA_CONFIG.SAMPLED_INTERVAL.test == 1


def test_cfg_from_list_int_into_float_key():
    cfg = small_cfg()
    cfg_from_list(["OPTIMIZATION.LR", "1"], cfg)
    assert cfg.OPTIMIZATION.LR == 1.0 and isinstance(cfg.OPTIMIZATION.LR, float)


def test_cfg_from_list_switches_between_auto_and_a_bool():
    cfg = cfg_from_yaml_file(REPO / "cfgs" / "waymo" / "bevmae_pretrain.yaml")
    assert cfg.MODEL.DECODER.SPARSE == "auto"
    for raw, want in (("False", False), ("auto", "auto"), ("True", True), ("auto", "auto")):
        cfg_from_list(["MODEL.DECODER.SPARSE", raw], cfg)
        assert cfg.MODEL.DECODER.SPARSE is want or cfg.MODEL.DECODER.SPARSE == want == "auto"
    with pytest.raises(ConfigError, match="is a bool, the config holds a str"):
        cfg_from_list(["DATA_CONFIG.DATASET", "True"], cfg)      # other strings keep their type


def test_cfg_from_list_list_values():
    cfg = small_cfg()
    cfg_from_list(["DATA_CONFIG.POINT_CLOUD_RANGE", "[0, 0, -2, 6.4, 6.4, 4]"], cfg)
    assert cfg.DATA_CONFIG.POINT_CLOUD_RANGE == [0, 0, -2, 6.4, 6.4, 4]
    assert isinstance(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, list)
    cfg_from_list(["OPTIMIZATION.MOMS", "0.9,0.8"], cfg)        # OpenPCDet's comma form
    assert cfg.OPTIMIZATION.MOMS == [0.9, 0.8] and isinstance(cfg.OPTIMIZATION.MOMS, list)


def test_cfg_from_list_section_value():
    cfg = small_cfg()
    cfg_from_list(["DATA_CONFIG.SAMPLED_INTERVAL", "train:2,test:3"], cfg)
    assert dict(cfg.DATA_CONFIG.SAMPLED_INTERVAL) == {"train": 2, "test": 3}


@pytest.mark.parametrize("key", ["OPTIMIZATION.NOPE", "NOPE.LR", "MODEL.DECODER.TYPE.X", "MODEL.VFE.POINT_TOKEN2"])
def test_cfg_from_list_unknown_key(key):
    cfg = small_cfg()
    before = copy.deepcopy(cfg)
    with pytest.raises(ConfigError, match=re.escape(key)):
        cfg_from_list([key, "1"], cfg)
    assert cfg == before


@pytest.mark.parametrize("key,value", [
    ("OPTIMIZATION.LR", "abc"),                     # str into float
    ("MODEL.DECODER.NUM_PRED_POINTS", "1.5"),        # float into int
    ("MODEL.DECODER.NUM_PRED_POINTS", "True"),       # bool into int
    ("MODEL.VFE.POINT_TOKEN", "1"),                  # int into bool
    ("MODEL.DECODER.TYPE", "3"),                     # int into str
])
def test_cfg_from_list_type_mismatch(key, value):
    cfg = small_cfg()
    with pytest.raises(ConfigError, match=re.escape(key)):
        cfg_from_list([key, value], cfg)


def test_cfg_from_list_odd_number_of_items():
    with pytest.raises(ConfigError):
        cfg_from_list(["OPTIMIZATION.LR"], small_cfg())


# ---------------------------------------------------------------------------------------------- validation

def masking_step(cfg):
    return next(s for s in cfg.DATA_CONFIG.DATA_PROCESSOR if s.NAME == "bev_mae_masking")


def test_shipped_cfg_and_tiny_cfg_validate():
    validate_config(make_tiny_cfg())
    validate_config(make_tiny_cfg("bevmae_pretrain_voxelnet"))


@pytest.mark.parametrize("ratio,shown", [(0, "0"), (1, "1"), (1.5, "1.5"), ("a", "'a'"), (-0.2, "-0.2"),
                                         (True, "True")])
def test_mask_ratio_out_of_range_rejected(ratio, shown):
    cfg = make_tiny_cfg()
    masking_step(cfg).MASK_RATIO = ratio
    with pytest.raises(ConfigError) as err:
        validate_config(cfg)
    message = str(err.value)
    assert "MASK_RATIO" in message
    assert re.search(r"MASK_RATIO\D{0,10}" + re.escape(shown) + r"(?![\d.])", message), message


@pytest.mark.parametrize("ratio", [0.01, 0.5, 0.7, 0.99])
def test_mask_ratio_inside_accepted(ratio):
    cfg = make_tiny_cfg()
    masking_step(cfg).MASK_RATIO = ratio
    validate_config(cfg)


def test_cell_size_must_equal_stride_times_voxel_size():
    cfg = make_tiny_cfg()
    masking_step(cfg).CELL_SIZE = [0.5, 0.5]
    with pytest.raises(ConfigError) as err:
        validate_config(cfg)
    message = str(err.value)
    assert "CELL_SIZE" in message and "0.5" in message          # the wrong value
    assert "VOXEL_SIZE" in message and "0.1" in message          # what it must match
    assert "0.8" in message                                      # and the right value

    # A voxel size change that leaves the old CELL_SIZE behind is caught as well.
    cfg = make_tiny_cfg()
    vox = next(s for s in cfg.DATA_CONFIG.DATA_PROCESSOR if s.NAME == "transform_points_to_voxels")
    vox.VOXEL_SIZE = [0.2, 0.2, 0.15]
    with pytest.raises(ConfigError, match="CELL_SIZE"):
        validate_config(cfg)
    masking_step(cfg).CELL_SIZE = [1.6, 1.6]
    validate_config(cfg)


def test_token_dim_must_equal_feature_count():
    cfg = make_tiny_cfg()
    cfg.MODEL.VFE.TOKEN_DIM = 4
    with pytest.raises(ConfigError) as err:
        validate_config(cfg)
    assert "TOKEN_DIM" in str(err.value) and "4" in str(err.value) and "5" in str(err.value)
    cfg = make_tiny_cfg()
    cfg.MODEL.VFE.TOKEN_DIM = 5
    validate_config(cfg)
    # xyz-only (cross-dataset) configs: width 3
    cfg = make_tiny_cfg()
    cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list = ["x", "y", "z"]
    cfg.MODEL.VFE.TOKEN_DIM = 3
    validate_config(cfg)


@pytest.mark.parametrize("stride", [4, 16, 1])
def test_bev_stride_other_than_encoder_stride_rejected(stride):
    cfg = make_tiny_cfg()
    masking_step(cfg).BEV_STRIDE = stride
    masking_step(cfg).pop("CELL_SIZE")
    with pytest.raises(ConfigError) as err:
        validate_config(cfg)
    assert "BEV_STRIDE" in str(err.value) and str(stride) in str(err.value)


def test_unknown_loss_key_rejected():
    cfg = make_tiny_cfg()
    cfg.MODEL.LOSS.W_CHAMFER = 1.0
    with pytest.raises(ConfigError) as err:
        validate_config(cfg)
    assert "MODEL.LOSS" in str(err.value) and "W_CHAMFER" in str(err.value)


def test_unknown_masking_key_rejected():
    cfg = make_tiny_cfg()
    masking_step(cfg).MASKED_RATIO = 0.7   # the official fork's spelling
    with pytest.raises(ConfigError, match="MASKED_RATIO"):
        validate_config(cfg)


def gt_sampling_cfg(tmp_path, disabled):
    np.save(tmp_path / "scan.npy", np.zeros((4, 5), dtype=np.float32))
    cfg = make_tiny_cfg(augment=True)
    data = cfg.DATA_CONFIG
    data.DATASET = "FolderDataset"
    data.DATA_PATH = str(tmp_path)
    data.DATA_AUGMENTOR.DISABLE_AUG_LIST = ["placeholder"] + (["gt_sampling"] if disabled else [])
    data.DATA_AUGMENTOR.AUG_CONFIG_LIST = [
        EasyDict(NAME="gt_sampling", USE_ROAD_PLANE=False, DB_INFO_PATH=["waymo_dbinfos_train.pkl"]),
        EasyDict(NAME="random_world_flip", ALONG_AXIS_LIST=["x"]),
    ]
    return cfg


def test_gt_sampling_not_disabled_is_refused_when_the_dataset_is_built(tmp_path):
    from pcdet_bevmae.datasets import build_dataset

    cfg = gt_sampling_cfg(tmp_path, disabled=False)
    with pytest.raises(ConfigError, match="gt_sampling"):
        build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    cfg = gt_sampling_cfg(tmp_path, disabled=True)
    dataset = build_dataset(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=True)
    assert [a.NAME for a in dataset.data_augmentor.queue] == ["random_world_flip"]


def test_the_modules_read_the_config_and_change_nothing(processor_for):
    """Validation fills the defaults once, when the config loads; building the network and the data processor
    reads it. From a config that never went through validation they read the defaults of defaults.py and still
    write nothing into it."""
    from conftest import DetectorDataset
    from pcdet_bevmae.config import to_plain
    from pcdet_bevmae.models import build_network

    cfg = validate_config(make_tiny_cfg())
    before = to_plain(cfg)
    model = build_network(cfg.MODEL, num_class=1, dataset=DetectorDataset(cfg))
    processor_for(cfg)
    assert to_plain(cfg) == before

    raw = make_tiny_cfg()
    step = next(s for s in raw.DATA_CONFIG.DATA_PROCESSOR if s.NAME == "bev_mae_masking")
    del step["COORD_TARGET"], raw.MODEL.DECODER["SPARSE"], raw.MODEL["LOSS"]
    before = to_plain(raw)
    bare = build_network(raw.MODEL, num_class=1, dataset=DetectorDataset(raw))
    masking = next(f for f in processor_for(raw).data_processor_queue
                   if getattr(getattr(f, "func", None), "__name__", "") == "bev_mae_masking")
    assert to_plain(raw) == before
    assert masking.keywords["config"]["COORD_TARGET"] == "isotropic"
    assert bare.bevmae_decoder.sparse == "auto" and (bare.w_coord, bare.w_density) == (1.0, 0.0)
    assert (model.w_coord, model.w_density) == (cfg.MODEL.LOSS.W_COORD, cfg.MODEL.LOSS.W_DENSITY)
