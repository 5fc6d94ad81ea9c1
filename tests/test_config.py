"""Config loading (`_BASE_CONFIG_`), `--set`, and the BEV-MAE validation rules."""
import copy
import re

import numpy as np
import pytest
import yaml
from easydict import EasyDict

from conftest import REPO, make_tiny_cfg, run_processor
from pcdet_bevmae.config import ConfigError, cfg_from_list, cfg_from_yaml_file
from pcdet_bevmae.defaults import MASKING_STEPS
from pcdet_bevmae.schema import resolve, validate_config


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


def pretraining_cfg_files():
    """Every shipped config that pre-trains (MODEL.NAME BEVMAE or VoxelMAE), relative to the repo."""
    found = []
    for path in sorted((REPO / "cfgs").rglob("*.yaml")):
        if cfg_from_yaml_file(path).get("MODEL", {}).get("NAME") in MASKING_STEPS:
            found.append(path.relative_to(REPO).as_posix())
    return found


@pytest.mark.parametrize("name", pretraining_cfg_files())
def test_every_shipped_pretraining_cfg_validates_and_builds_its_processor(name, processor_for):
    """The checks must accept what the project ships (a new check too strict breaks a user's run at start)."""
    cfg = validate_config(cfg_from_yaml_file(REPO / name))
    masking = processor_for(cfg).data_processor_queue[-1]
    assert masking.func.__name__ == MASKING_STEPS[cfg.MODEL.NAME]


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
    reads it and writes nothing into it, validated or not."""
    from conftest import DetectorDataset
    from pcdet_bevmae.config import to_plain
    from pcdet_bevmae.models import build_network

    for cfg in (validate_config(make_tiny_cfg()), make_tiny_cfg()):
        before = to_plain(cfg)
        build_network(cfg.MODEL, num_class=1, dataset=DetectorDataset(cfg))
        processor_for(cfg)
        assert to_plain(cfg) == before


def cloud_in_tiny_range(seed=0, count=3000):
    from conftest import TINY_RANGE

    low, high = np.array(TINY_RANGE[:3]), np.array(TINY_RANGE[3:])
    xyz = np.random.default_rng(seed).uniform(low + 0.01, high - 0.01, (count, 3))
    return np.concatenate([xyz, np.zeros((count, 2))], axis=1).astype(np.float32)


def test_a_masking_step_without_its_optional_keys_masks_and_targets_as_documented(processor_for):
    """Without MASK_RATIO and COORD_TARGET the step masks 70% of the non-empty cells (round half up) and gives
    offsets to the cell centre in units of the cell's x size on every axis."""
    cfg = make_tiny_cfg()
    step = next(s for s in cfg.DATA_CONFIG.DATA_PROCESSOR if s.NAME == "bev_mae_masking")
    del step["MASK_RATIO"], step["COORD_TARGET"]
    step.pop("CELL_SIZE", None)
    out = run_processor(processor_for(cfg), cloud_in_tiny_range())

    pcr = np.array(cfg.DATA_CONFIG.POINT_CLOUD_RANGE, dtype=np.float64)
    vox = next(s for s in cfg.DATA_CONFIG.DATA_PROCESSOR if s.NAME == "transform_points_to_voxels")
    cell = np.array(vox.VOXEL_SIZE[:2], dtype=np.float64) * step.BEV_STRIDE
    coords = out["voxel_coords"]
    nonempty = {(int(y) // step.BEV_STRIDE, int(x) // step.BEV_STRIDE) for _, y, x in coords}
    assert len(out["bev_mask_cells"]) == int(0.7 * len(nonempty) + 0.5)

    cells = out["bev_mask_cells"][out["bev_mask_point_cell"]].astype(np.float64)
    centre = np.stack([pcr[0] + (cells[:, 1] + 0.5) * cell[0], pcr[1] + (cells[:, 0] + 0.5) * cell[1],
                       np.full(len(cells), (pcr[2] + pcr[5]) / 2)], axis=1)
    points = out["points"][:, :3].astype(np.float64)
    masked = {tuple(c) for c in out["bev_mask_cells"].tolist()}
    in_masked = [(np.floor((y - pcr[1]) / cell[1]), np.floor((x - pcr[0]) / cell[0])) in masked for x, y, _ in points]
    assert sum(in_masked) > 100
    np.testing.assert_allclose(out["bev_mask_points"], (points[in_masked] - centre) / cell[0], atol=1e-5)


def test_a_decoder_without_sparse_and_a_network_without_loss_use_the_documented_defaults():
    """SPARSE missing: the sparse conv on CPU, the dense one on CUDA; LOSS missing: the Chamfer term only (no
    density head is built)."""
    from conftest import DetectorDataset
    from pcdet_bevmae.models import build_network

    cfg = make_tiny_cfg()
    del cfg.MODEL.DECODER["SPARSE"], cfg.MODEL["LOSS"]
    model = build_network(cfg.MODEL, num_class=1, dataset=DetectorDataset(cfg))
    decoder = model.bevmae_decoder
    assert decoder.reads_encoded_tensor("cpu") and not decoder.reads_encoded_tensor("cuda")
    assert decoder.coord_head is not None and decoder.density_head is None


def test_a_transformer_decoder_without_its_keys_takes_8_cell_windows_and_8_heads():
    from pcdet_bevmae.models.decoders import BEVMAEDecoder

    decoder = BEVMAEDecoder(EasyDict(TYPE="transformer"), input_channels=16)
    tokens, valid = decoder.blocks.partition(torch_zeros(1, 16, 10, 20))
    assert tokens.shape == (2 * 3, 64, 16) and valid.shape == (6, 64)      # ceil(10 / 8) x ceil(20 / 8) windows
    with pytest.raises(ConfigError, match="NUM_HEADS = 8: must divide the 12 BEV channels"):
        BEVMAEDecoder(EasyDict(TYPE="transformer"), input_channels=12)


def torch_zeros(*shape):
    import torch

    return torch.zeros(*shape)


@pytest.mark.parametrize("build", ["decoder", "vfe", "voxel_decoder", "encoder"])
def test_a_module_built_from_a_raw_config_part_gets_the_schemas_errors(build):
    from pcdet_bevmae.datasets.point_feature_encoder import PointFeatureEncoder
    from pcdet_bevmae.models.decoders import BEVMAEDecoder
    from pcdet_bevmae.models.vfe import PointTokenVFE
    from pcdet_bevmae.models.voxel_mae import VoxelMAEDecoder

    cases = {
        "decoder": (lambda: BEVMAEDecoder(EasyDict(TYPE="conv5x5"), input_channels=8), "MODEL.DECODER.TYPE"),
        "vfe": (lambda: PointTokenVFE(EasyDict(NAME="PointTokenVFE", POINT_TOKEN="yes"), num_point_features=4),
                "MODEL.VFE.POINT_TOKEN"),
        "voxel_decoder": (lambda: VoxelMAEDecoder(EasyDict(NUM_PRED_POINTS=0), {}, 8), "NUM_PRED_POINTS"),
        "encoder": (lambda: PointFeatureEncoder(EasyDict(encoding_type="absolute_coordinates_encoding",
                                                         src_feature_list=["x", "y", "z"],
                                                         used_feature_list=["x", "y", "z", "intensity"])),
                    r"\['intensity'\] are not among the columns"),
    }
    make, key = cases[build]
    with pytest.raises(ConfigError, match=key):
        make()


@pytest.mark.parametrize("key,value", [("SEED", "3"), ("SEED", 1.5), ("SEED", True), ("SEED", -1),
                                       ("MAX_BAD_SAMPLE_FRACTION", 1.5), ("MAX_BAD_SAMPLE_FRACTION", -0.1),
                                       ("MAX_BAD_SAMPLE_FRACTION", "0.1"), ("DROP_REPEATED_SWEEPS", "yes"),
                                       ("DROP_REPEATED_SWEEPS", 1)])
def test_a_bad_dataset_key_is_refused_naming_it(key, value):
    cfg = make_tiny_cfg()
    cfg.DATA_CONFIG[key] = value
    with pytest.raises(ConfigError) as err:
        validate_config(cfg)
    assert f"DATA_CONFIG.{key} = {value!r}" in str(err.value)
    with pytest.raises(ConfigError, match=f"DATA_CONFIG.{key}"):    # a dataset built without validation too
        resolve("dataset", cfg.DATA_CONFIG)


@pytest.mark.parametrize("key,value", [("SEED", 0), ("SEED", 12345), ("MAX_BAD_SAMPLE_FRACTION", 0),
                                       ("MAX_BAD_SAMPLE_FRACTION", 1), ("MAX_BAD_SAMPLE_FRACTION", 0.25),
                                       ("DROP_REPEATED_SWEEPS", True)])
def test_good_dataset_keys_are_accepted_and_read(key, value):
    cfg = make_tiny_cfg()
    cfg.DATA_CONFIG[key] = value
    validate_config(cfg)
    assert resolve("dataset", cfg.DATA_CONFIG)[key] == value


def test_the_dataset_seed_default_seeds_the_samples(tmp_path):
    """A dataset built from a config without SEED draws the same masks as one given SEED 0, and other masks
    than SEED 1."""
    from pcdet_bevmae.datasets import build_dataset

    np.save(tmp_path / "scan.npy", cloud_in_tiny_range(seed=5)[:, :4])
    masks = {}
    for seed in (None, 0, 1):
        cfg = make_tiny_cfg()
        data = cfg.DATA_CONFIG
        data.DATASET, data.DATA_PATH = "FolderDataset", str(tmp_path)
        data.POINT_FEATURE_ENCODING.used_feature_list = ["x", "y", "z", "intensity"]
        data.POINT_FEATURE_ENCODING.src_feature_list = ["x", "y", "z", "intensity"]
        cfg.DATA_CONFIG.pop("SEED", None)
        if seed is not None:
            data.SEED = seed
        masks[seed] = build_dataset(data, cfg.CLASS_NAMES, training=True)[0]["bev_mask_cells"].tolist()
    assert masks[None] == masks[0] != masks[1]
