"""Pre-trained weights → detectors without OpenPCDet: key tables, check_transfer, export, the reporting loader,
the nuScenes pre-training configs, and detector configs refused with a clear message."""
import hashlib
import logging
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from easydict import EasyDict
from torch import nn

from pcdet_bevmae.openpcdet import bridge as openpcdet
from pcdet_bevmae.openpcdet import train as openpcdet_train
from pcdet_bevmae.config import cfg_from_yaml_file
from pcdet_bevmae.checkpoints.files import checkpoint_state, load_model_state, save_checkpoint
from pcdet_bevmae.models import BACKBONES_3D, BEVMAE, build_network
from pcdet_bevmae.models.vfe import MeanVFE
from pcdet_bevmae.probe import features as probe_features
from pcdet_bevmae.schema import validate_config
from pcdet_bevmae.transfer import (
    FIRST_LAYER_KEY, PretrainedLoadError, TransferError, check_transfer, describe_encoder, export_backbone,
    input_channel_order, load_pretrained, plan_transfer, spconv_weight_keys,
)

from conftest import DetectorDataset, run_python, train_in_process  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TOOLS = REPO / "tools"
# OpenPCDet importable (installed, or the tree of $OPENPCDET_SRC), even when it does not work here (a dependency
# missing): the tests of "without OpenPCDet" do not apply then.
PCDET_IMPORTABLE = openpcdet.pcdet_importable()

# sha256[:16] of the sorted "key [shape]" lines of OpenPCDet's own state dicts (master 8cacccec, 5 input channels).
STOCK_TABLES = {
    ("VoxelResBackBone8x", None): (142, "5479d32efc43764e"),
    ("VoxelResBackBone8x", False): (126, "db9a06f36818d8ef"),
    ("VoxelBackBone8x", None): (72, "0700821563da0c02"),
}
# OpenPCDet's kitti_models/second.yaml, pv_rcnn.yaml, voxel_rcnn_car.yaml and second_iou.yaml (the same table: 4 input
# channels x, y, z, intensity), from their stock detectors built by OpenPCDet.
KITTI_TABLE = (72, "fc9dff9305ecc402")
KITTI_CFG = "cfgs/kitti/bevmae_second.yaml"
WAYMO_FEATURES = ["x", "y", "z", "intensity", "elongation"]
NUSCENES_FEATURES = ["x", "y", "z", "intensity", "timestamp"]


def table_fingerprint(state):
    lines = sorted(f"{k} [{','.join(map(str, v.shape))}]" for k, v in state.items())
    return len(lines), hashlib.sha256(("\n".join(lines) + "\n").encode()).hexdigest()[:16]


FakeDataset = DetectorDataset


def pretrain_model(cfg_rel, seed=0):
    cfg = validate_config(cfg_from_yaml_file(REPO / cfg_rel))
    torch.manual_seed(seed)
    model = build_network(cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=FakeDataset(cfg))
    with torch.no_grad():  # distinct, non-initial values everywhere
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
        for name, b in model.named_buffers():
            if b.is_floating_point():
                b.add_(torch.rand_like(b))
    return model


def save(model, path, **extra):
    state = checkpoint_state(model, epoch=3, it=30)
    state.update(extra)
    save_checkpoint(state, path)
    return path


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpts")
    res = pretrain_model("cfgs/waymo/bevmae_pretrain.yaml")
    plain = pretrain_model("cfgs/waymo/bevmae_pretrain_voxelnet.yaml")
    nobias = pretrain_model("cfgs/nuscenes/bevmae_transfusion_lidar.yaml")
    out = {"res": save(res, root / "res.pth"), "plain": save(plain, root / "plain.pth"),
           "nobias": save(nobias, root / "nobias.pth"), "res_model": res,
           "kitti": save(pretrain_model(KITTI_CFG), root / "kitti.pth")}
    # The same weights as spconv 1.x stored them: [kD, kH, kW, in, out].
    state = checkpoint_state(res)
    keys = spconv_weight_keys(res)
    state["model_state"] = {k: (v.permute(1, 2, 3, 4, 0).contiguous() if k in keys else v)
                            for k, v in state["model_state"].items()}
    out["spconv1"] = root / "spconv1.pth"
    save_checkpoint(state, out["spconv1"])
    out["spconv1_keys"] = keys
    return out


DATASETS = {
    "waymo_dataset.yaml": {"POINT_CLOUD_RANGE": [-75.2, -75.2, -2, 75.2, 75.2, 4], "voxel": [0.1, 0.1, 0.15],
                           "features": WAYMO_FEATURES},
    "nuscenes_dataset.yaml": {"POINT_CLOUD_RANGE": [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0], "voxel": [0.1, 0.1, 0.2],
                              "features": NUSCENES_FEATURES},
    "kitti_dataset.yaml": {"POINT_CLOUD_RANGE": [0, -40, -3, 70.4, 40, 1], "voxel": [0.05, 0.05, 0.1],
                           "features": ["x", "y", "z", "intensity"]},
}


@pytest.fixture(scope="module")
def det_tree(tmp_path_factory):
    """An OpenPCDet-like tools/cfgs tree: detector configs whose `_BASE_CONFIG_: cfgs/dataset_configs/...` paths are
    relative to tools/, as in OpenPCDet (stand-ins for the stock configs, same encoder sections)."""
    tools = tmp_path_factory.mktemp("opc") / "tools"
    (tools / "cfgs" / "dataset_configs").mkdir(parents=True)
    for name, spec in DATASETS.items():
        data = {"DATASET": "X", "POINT_CLOUD_RANGE": spec["POINT_CLOUD_RANGE"],
                "POINT_FEATURE_ENCODING": {"encoding_type": "absolute_coordinates_encoding",
                                           "used_feature_list": spec["features"], "src_feature_list": spec["features"]},
                "DATA_PROCESSOR": [{"NAME": "mask_points_and_boxes_outside_range", "REMOVE_OUTSIDE_BOXES": True},
                                   {"NAME": "transform_points_to_voxels", "VOXEL_SIZE": spec["voxel"],
                                    "MAX_POINTS_PER_VOXEL": 5,
                                    "MAX_NUMBER_OF_VOXELS": {"train": 1000, "test": 1000}}]}
        (tools / "cfgs" / "dataset_configs" / name).write_text(yaml.safe_dump(data))

    def det(group, name, dataset, backbone, **extra):
        (tools / "cfgs" / group).mkdir(exist_ok=True)
        cfg = {"CLASS_NAMES": ["car"], "DATA_CONFIG": {"_BASE_CONFIG_": f"cfgs/dataset_configs/{dataset}"},
               "MODEL": {"NAME": "CenterPoint", "VFE": {"NAME": "MeanVFE"}, "BACKBONE_3D": {"NAME": backbone, **extra},
                         "MAP_TO_BEV": {"NAME": "HeightCompression", "NUM_BEV_FEATURES": 256}}}
        path = tools / "cfgs" / group / name
        path.write_text(yaml.safe_dump(cfg))
        return path

    return {
        "centerpoint": det("waymo_models", "centerpoint.yaml", "waymo_dataset.yaml", "VoxelResBackBone8x"),
        "centerpoint_without_resnet": det("waymo_models", "centerpoint_without_resnet.yaml", "waymo_dataset.yaml",
                                          "VoxelBackBone8x"),
        "transfusion_lidar": det("nuscenes_models", "transfusion_lidar.yaml", "nuscenes_dataset.yaml",
                                 "VoxelResBackBone8x", USE_BIAS=False),
        "cbgs_voxel01": det("nuscenes_models", "cbgs_voxel01_res3d_centerpoint.yaml", "nuscenes_dataset.yaml",
                            "VoxelResBackBone8x"),
        "pillar": det("waymo_models", "pillar.yaml", "waymo_dataset.yaml", "PillarBackBone8x"),
        "kitti_second": det("kitti_models", "second.yaml", "kitti_dataset.yaml", "VoxelBackBone8x"),
        "tools": tools,
    }


def run_check(ckpt, cfg_file, **kwargs):
    lines = []
    code = check_transfer(ckpt, cfg_file, builder="project", out=lines.append, **kwargs)
    return code, "\n".join(lines)


# --------------------------------------------------------------------------------------------- key tables


@pytest.mark.parametrize("name,use_bias", list(STOCK_TABLES))
def test_project_encoders_match_openpcdet_key_tables(name, use_bias):
    cfg = EasyDict(NAME=name) if use_bias is None else EasyDict(NAME=name, USE_BIAS=use_bias)
    encoder = BACKBONES_3D[name](model_cfg=cfg, input_channels=5, grid_size=np.array([1504, 1504, 40]))
    assert table_fingerprint(encoder.state_dict()) == STOCK_TABLES[(name, use_bias)]


@pytest.mark.parametrize("cfg_rel,table", [
    ("cfgs/waymo/bevmae_pretrain.yaml", ("VoxelResBackBone8x", None)),
    ("cfgs/waymo/bevmae_pretrain_voxelnet.yaml", ("VoxelBackBone8x", None)),
    ("cfgs/nuscenes/bevmae_transfusion_lidar.yaml", ("VoxelResBackBone8x", False)),
    ("cfgs/nuscenes/bevmae_cbgs_voxel0075_res3d_centerpoint.yaml", ("VoxelResBackBone8x", None)),
    ("cfgs/nuscenes/bevmae_cbgs_voxel01_res3d_centerpoint.yaml", ("VoxelResBackBone8x", None)),
])
def test_every_pretraining_config_gives_its_targets_backbone_table(cfg_rel, table):
    state = pretrain_model(cfg_rel).state_dict()
    backbone = {k[len("backbone_3d."):]: v for k, v in state.items() if k.startswith("backbone_3d.")}
    assert table_fingerprint(backbone) == STOCK_TABLES[table]
    assert {k.split(".")[0] for k in state} == {"global_step", "vfe", "backbone_3d", "bevmae_decoder"}


def test_the_kitti_config_gives_the_voxelnet_familys_table():
    encoder = BACKBONES_3D["VoxelBackBone8x"](model_cfg=EasyDict(NAME="VoxelBackBone8x"), input_channels=4,
                                              grid_size=np.array([1408, 1600, 40]))
    assert table_fingerprint(encoder.state_dict()) == KITTI_TABLE
    state = pretrain_model(KITTI_CFG).state_dict()
    backbone = {k[len("backbone_3d."):]: v for k, v in state.items() if k.startswith("backbone_3d.")}
    assert table_fingerprint(backbone) == KITTI_TABLE
    assert tuple(backbone["conv_input.0.weight"].shape) == (16, 3, 3, 3, 4)


NUSCENES_TABLE = {  # issue 4's table: config -> (range, voxel, max points, max voxels train, cell, USE_BIAS)
    "bevmae_transfusion_lidar": ([-54, -54, -5, 54, 54, 3], [0.075, 0.075, 0.2], 10, 120000, [0.6, 0.6], False),
    "bevmae_cbgs_voxel0075_res3d_centerpoint": ([-54, -54, -5, 54, 54, 3], [0.075, 0.075, 0.2], 10, 120000,
                                                [0.6, 0.6], None),
    "bevmae_cbgs_voxel01_res3d_centerpoint": ([-51.2, -51.2, -5, 51.2, 51.2, 3], [0.1, 0.1, 0.2], 10, 60000,
                                              [0.8, 0.8], None),
}


@pytest.mark.parametrize("name", list(NUSCENES_TABLE))
def test_nuscenes_pretraining_configs(name):
    path = REPO / "cfgs" / "nuscenes" / f"{name}.yaml"
    cfg = validate_config(cfg_from_yaml_file(path))
    pcr, voxel, max_points, max_voxels, cell, bias = NUSCENES_TABLE[name]
    data = cfg.DATA_CONFIG
    steps = {s.NAME: s for s in data.DATA_PROCESSOR}
    assert data.DATASET == "NuScenesDataset" and data.MAX_SWEEPS == 10
    assert data.POINT_FEATURE_ENCODING.used_feature_list == NUSCENES_FEATURES
    assert data.POINT_CLOUD_RANGE == pytest.approx(pcr)
    assert steps["transform_points_to_voxels"].VOXEL_SIZE == pytest.approx(voxel)
    assert steps["transform_points_to_voxels"].MAX_POINTS_PER_VOXEL == max_points
    assert steps["transform_points_to_voxels"].MAX_NUMBER_OF_VOXELS.train == max_voxels
    assert steps["bev_mae_masking"].CELL_SIZE == pytest.approx(cell)
    assert cfg.MODEL.BACKBONE_3D.get("USE_BIAS", None) is bias
    assert not data.BALANCED_RESAMPLING and "gt_sampling" in data.DATA_AUGMENTOR.DISABLE_AUG_LIST
    # OpenPCDet's cfg_from_yaml_file does not follow a base's own _BASE_CONFIG_: one level only.
    raw = yaml.safe_load(path.read_text())
    assert "_BASE_CONFIG_" not in raw
    base = yaml.safe_load((REPO / raw["DATA_CONFIG"]["_BASE_CONFIG_"]).read_text())
    assert "_BASE_CONFIG_" not in base
    waymo = cfg_from_yaml_file(REPO / "cfgs" / "waymo" / "bevmae_pretrain.yaml")
    assert dict(cfg.MODEL, BACKBONE_3D=None) == dict(waymo.MODEL, BACKBONE_3D=None)
    assert cfg.OPTIMIZATION == validate_config(waymo).OPTIMIZATION


# --------------------------------------------------------------------------------------------- check_transfer


@pytest.mark.parametrize("ckpt,target,loaded", [
    ("res", "centerpoint", "backbone_3d: 142/142"),
    ("res", "cbgs_voxel01", "backbone_3d: 142/142"),
    ("plain", "centerpoint_without_resnet", "backbone_3d: 72/72"),
    ("nobias", "transfusion_lidar", "backbone_3d: 126/126"),
    ("kitti", "kitti_second", "backbone_3d: 72/72"),
])
def test_check_transfer_ok_for_each_target(ckpts, det_tree, ckpt, target, loaded, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # _BASE_CONFIG_ resolves from the config's own tools/ folder, not the cwd
    code, text = run_check(ckpts[ckpt], det_tree[target])
    assert code == 0, text
    assert loaded in text and "vfe: 0/0" in text and "RESULT: OK" in text
    # what the detector leaves out is listed: the decoder's conv, BN (5) and point head (2); no density head by default
    assert "bevmae_decoder.* (8)" in text


def test_check_transfer_biases_into_bias_free_encoder_load_with_a_note(ckpts, det_tree):
    code, text = run_check(ckpts["res"], det_tree["transfusion_lidar"])
    assert code == 0 and "backbone_3d: 126/126" in text
    assert "16 block biases are dropped" in text and "bevmae_transfusion_lidar.yaml" in text


def test_check_transfer_fails_on_wrong_layout(ckpts, det_tree):
    code, text = run_check(ckpts["res"], det_tree["centerpoint_without_resnet"])
    assert code == 1
    assert "backbone_3d: 24/72" in text and "shape mismatches: 6" in text and "missing from the checkpoint: 42" in text
    assert "backbone_3d.conv4.0.0.weight: detector (64, 3, 3, 3, 64), checkpoint (128, 3, 3, 3, 64)" in text
    assert "bevmae_pretrain_voxelnet.yaml" in text and "RESULT: FAIL - 48 of 72" in text


def test_check_transfer_waymo_voxelnet_into_kitti_names_the_first_layer(ckpts, det_tree):
    code, text = run_check(ckpts["plain"], det_tree["kitti_second"])
    assert code == 1 and "backbone_3d: 71/72" in text
    assert f"{FIRST_LAYER_KEY}: detector (16, 3, 3, 3, 4), checkpoint (16, 3, 3, 3, 5)" in text
    assert "--keep_features" in text and "pre-train with the detector's POINT_FEATURE_ENCODING" in text


def test_check_transfer_fails_on_missing_biases(ckpts, det_tree):
    code, text = run_check(ckpts["nobias"], det_tree["centerpoint"])
    assert code == 1 and "missing from the checkpoint: 16" in text
    assert "backbone_3d.conv1.0.conv1.bias: detector (16,)" in text and "USE_BIAS" in text


def test_check_transfer_reports_spconv1_layouts(ckpts, det_tree):
    code, text = run_check(ckpts["spconv1"], det_tree["centerpoint"])
    assert code == 0, text
    assert "spconv 1.x layouts: 21 weights" in text
    assert "backbone_3d.conv_input.0.weight: (3, 3, 3, 5, 16) -> (16, 3, 3, 3, 5)" in text


def test_check_transfer_first_layer_mismatch_and_feature_names(ckpts, det_tree, tmp_path):
    xyzi = tmp_path / "xyzi.pth"
    export_backbone(ckpts["res"], xyzi, keep_features=["x", "y", "z", "intensity"], feature_list=WAYMO_FEATURES,
                    out=lambda _: None)
    code, text = run_check(xyzi, det_tree["centerpoint"])
    assert code == 1 and "backbone_3d: 141/142" in text
    assert f"{FIRST_LAYER_KEY}: detector (16, 3, 3, 3, 5), checkpoint (16, 3, 3, 3, 4)" in text
    assert "--keep_features" in text
    # Same width, other features (Waymo elongation read as nuScenes timestamp): loads, with a warning.
    code, text = run_check(_export(ckpts, tmp_path), det_tree["transfusion_lidar"])
    assert code == 0 and "warning: the checkpoint's input channels are ['x', 'y', 'z', 'intensity', 'elongation']" in text


def _export(ckpts, tmp_path):
    path = tmp_path / "res_backbone.pth"
    export_backbone(ckpts["res"], path, feature_list=WAYMO_FEATURES, out=lambda _: None)
    return path


def test_check_transfer_cli_exit_codes(ckpts, det_tree, tmp_path):
    def check(detector):
        return run_python(TOOLS / "check_transfer.py", ["--ckpt", ckpts["res"], "--cfg_file", det_tree[detector],
                                                        "--builder", "project"], cwd=tmp_path)
    ok = check("centerpoint")
    assert ok.returncode == 0, ok.output
    assert "backbone_3d: 142/142" in ok.stdout
    bad = check("centerpoint_without_resnet")
    assert bad.returncode == 1 and "RESULT: FAIL" in bad.stdout
    unknown = check("pillar")
    assert unknown.returncode == 2 and "PillarBackBone8x" in unknown.stderr and "OpenPCDet" in unknown.stderr


def test_detector_config_base_elsewhere_needs_base_dir(ckpts, det_tree, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # outside a cfgs/ tree the base resolves from the cwd, as in OpenPCDet
    moved = tmp_path / "my_centerpoint.yaml"
    moved.write_text(det_tree["centerpoint"].read_text())
    with pytest.raises(TransferError, match="--base_dir"):
        run_check(ckpts["res"], moved)
    code, _ = run_check(ckpts["res"], moved, base_dir=det_tree["tools"])
    assert code == 0


# --------------------------------------------------------------------------------------------- export


def test_export_backbone_only(ckpts, tmp_path):
    out = tmp_path / "sub" / "backbone.pth"
    lines = []
    export_backbone(ckpts["res"], out, feature_list=WAYMO_FEATURES, out=lines.append)
    state = torch.load(out, map_location="cpu", weights_only=True)
    assert set(state) == {"model_state", "version", "used_feature_list", "config", "encoder_class", "package_version"}
    assert state["version"].startswith("pcdet_bevmae+") and state["used_feature_list"] == WAYMO_FEATURES
    assert state["encoder_class"] == "VoxelResBackBone8x" and state["config"] is None
    source = ckpts["res_model"].state_dict()
    assert list(state["model_state"]) == [k for k in source if k.startswith("backbone_3d.")]
    assert all(torch.equal(v, source[k]) for k, v in state["model_state"].items())
    assert not [p for p in out.parent.iterdir() if p.name != "backbone.pth"]  # no temp file left
    text = "\n".join(lines)
    assert "142 backbone_3d keys" in text and "left out 10 keys: global_step (1), vfe.* (1), bevmae_decoder.* (8)" in text


def test_export_keep_features_slices_first_layer_by_name(ckpts, tmp_path):
    out = tmp_path / "xyz_int.pth"
    lines = []
    export_backbone(ckpts["res"], out, keep_features=["intensity", "x", "y", "z"], feature_list=WAYMO_FEATURES,
                    out=lines.append)
    state = torch.load(out, map_location="cpu", weights_only=True)
    before = ckpts["res_model"].state_dict()[FIRST_LAYER_KEY]
    after = state["model_state"][FIRST_LAYER_KEY]
    assert tuple(after.shape) == (16, 3, 3, 3, 4)
    assert torch.equal(after, before[..., [0, 1, 2, 3]])  # OpenPCDet's order: x, y, z first
    assert state["used_feature_list"] == ["x", "y", "z", "intensity"]
    assert "(16, 3, 3, 3, 5) -> (16, 3, 3, 3, 4)" in "\n".join(lines)
    # Re-export from the export: the stored feature list names its channels.
    xyz = tmp_path / "xyz.pth"
    export_backbone(out, xyz, keep_features=["x", "y", "z"], out=lambda _: None)
    assert torch.equal(torch.load(xyz, weights_only=True)["model_state"][FIRST_LAYER_KEY], before[..., :3])
    # nuScenes-style reorder: pick elongation as the 4th channel.
    swap = tmp_path / "swap.pth"
    export_backbone(ckpts["res"], swap, keep_features=["x", "y", "z", "elongation"], feature_list=WAYMO_FEATURES,
                    out=lambda _: None)
    assert torch.equal(torch.load(swap, weights_only=True)["model_state"][FIRST_LAYER_KEY], before[..., [0, 1, 2, 4]])


def test_export_reads_features_stored_in_the_checkpoint_and_not_the_run_folder(tmp_path):
    """A checkpoint written with its config carries its (4-feature) list; the run folder's 5-feature config copy
    and log lines naming other features are not read."""
    cfg = cfg_from_yaml_file(REPO / "cfgs" / "waymo" / "bevmae_pretrain.yaml")
    cfg.DATA_CONFIG.DATASET = "FolderDataset"
    cfg.DATA_CONFIG.COLUMNS = "x,y,z,intensity"
    validate_config(cfg)
    model = build_network(cfg.MODEL, num_class=3, dataset=FakeDataset(cfg))
    run = tmp_path / "run"
    (run / "ckpt").mkdir(parents=True)
    (run / "bevmae_pretrain.yaml").write_text((REPO / "cfgs" / "waymo" / "bevmae_pretrain.yaml").read_text())
    (run / "train_20261201-120000.log").write_text("INFO  cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list: "
                                                   "['x', 'y', 'z', 'timestamp']\n")
    ckpt = run / "ckpt" / "checkpoint_epoch_1.pth"
    save_checkpoint(checkpoint_state(model, epoch=1, it=1, cfg=cfg), ckpt)
    lines = []
    state = export_backbone(ckpt, tmp_path / "o.pth", keep_features=["x", "y", "intensity", "z"], out=lines.append)
    assert "pre-training features (from the checkpoint): ['x', 'y', 'z', 'intensity']" in "\n".join(lines)
    assert state["config"]["DATA_CONFIG"]["COLUMNS"] == ["x", "y", "z", "intensity"]
    assert torch.equal(state["model_state"][FIRST_LAYER_KEY], model.state_dict()[FIRST_LAYER_KEY])


def test_export_of_an_old_checkpoint_guesses_the_features_and_says_so(ckpts, tmp_path):
    """A checkpoint with no stored feature list (as written before, or by OpenPCDet): the stock list of its first
    layer's width, with a note; a width no stock list has is refused with the flag to pass."""
    raw = torch.load(ckpts["res"], weights_only=True)
    old = {k: raw[k] for k in ("epoch", "it", "model_state", "optimizer_state", "version")}
    save_checkpoint(old, tmp_path / "old.pth")
    lines = []
    state = export_backbone(tmp_path / "old.pth", tmp_path / "o.pth", keep_features=["x", "y", "z"], out=lines.append)
    text = "\n".join(lines)
    assert "a guess from the first layer's width (5 input channels" in text and "--feature_list" in text
    assert "['x', 'y', 'z', 'intensity', 'elongation']" in text
    before = ckpts["res_model"].state_dict()[FIRST_LAYER_KEY]
    assert torch.equal(state["model_state"][FIRST_LAYER_KEY], before[..., :3])
    odd = dict(old, model_state=dict(old["model_state"]))
    odd["model_state"][FIRST_LAYER_KEY] = torch.zeros(16, 3, 3, 3, 7)
    save_checkpoint(odd, tmp_path / "odd.pth")
    with pytest.raises(TransferError, match="needs the pre-training feature list"):
        export_backbone(tmp_path / "odd.pth", tmp_path / "o7.pth", keep_features=["x", "y", "z"], out=lambda _: None)


@pytest.mark.parametrize("kwargs,match", [
    ({"keep_features": ["x", "y", "z", "timestamp"], "feature_list": WAYMO_FEATURES}, "not among"),
    ({"keep_features": ["x", "y", "intensity"], "feature_list": WAYMO_FEATURES}, "x, y, z"),
    ({"keep_features": ["x", "y", "z", "z"], "feature_list": WAYMO_FEATURES}, "twice"),
    ({"feature_list": ["x", "y", "z"]}, "3 input channels, but"),
])
def test_export_errors(ckpts, tmp_path, kwargs, match):
    with pytest.raises(TransferError, match=match):
        export_backbone(ckpts["res"], tmp_path / "o.pth", out=lambda _: None, **kwargs)
    assert not (tmp_path / "o.pth").exists()


def test_export_cli(ckpts, tmp_path):
    out = tmp_path / "cli.pth"
    export = TOOLS / "export_pretrained.py"
    proc = run_python(export, ["--ckpt", ckpts["res"], "--out", out, "--keep_features", "x,y,z", "--feature_list",
                               ",".join(WAYMO_FEATURES)])
    assert proc.returncode == 0, proc.stderr
    assert "(16, 3, 3, 3, 5) -> (16, 3, 3, 3, 3)" in proc.stdout and out.is_file()
    proc = run_python(export, ["--ckpt", ckpts["res"], "--out", out, "--keep_features", "x,y,z,timestamp"])
    # no feature list stored: the guess (Waymo's five) does not hold timestamp, and the error says it guessed
    assert proc.returncode == 2 and "not among" in proc.stderr and "a guess from the first layer" in proc.stderr


# --------------------------------------------------------------------------------------------- reporting loader


class TinyDetector(nn.Module):
    """A detector's top-level layout: global_step, vfe, backbone_3d, dense_head."""

    def __init__(self, backbone="VoxelResBackBone8x", use_bias=None, channels=5):
        super().__init__()
        self.register_buffer("global_step", torch.LongTensor(1).zero_())
        self.vfe = MeanVFE(EasyDict(NAME="MeanVFE"), channels)
        cfg = EasyDict(NAME=backbone) if use_bias is None else EasyDict(NAME=backbone, USE_BIAS=use_bias)
        self.backbone_3d = BACKBONES_3D[backbone](model_cfg=cfg, input_channels=channels,
                                                  grid_size=np.array([64, 64, 40]))
        self.dense_head = nn.Linear(4, 2)


def capture():
    logger = logging.getLogger(f"test_transfer.{id(object())}")
    logger.handlers.clear()
    logger.propagate = False
    logger.setLevel(logging.INFO)
    records = []

    class _H(logging.Handler):
        def emit(self, record):
            records.append(record.getMessage())
    logger.addHandler(_H())
    return logger, records


def test_reporting_loader_reports_per_module(ckpts):
    model = TinyDetector()
    logger, lines = capture()
    report = load_pretrained(model, ckpts["res"], logger=logger)
    source = ckpts["res_model"].state_dict()
    assert all(torch.equal(v, source[k]) for k, v in model.state_dict().items() if k.startswith("backbone_3d."))
    assert "global_step: 1/1" in lines and "dense_head: 0/2" in lines and "backbone_3d: 142/142" in lines
    assert lines[-1] == "==> Done (loaded 143/145)"
    assert len(report.loaded) == 143


def test_reporting_loader_strict_failure_names_every_weight(ckpts):
    model = TinyDetector()  # biases in the blocks; the checkpoint has none
    before = {k: v.clone() for k, v in model.state_dict().items()}
    logger, _ = capture()
    with pytest.raises(PretrainedLoadError) as err:
        load_pretrained(model, ckpts["nobias"], logger=logger)
    text = str(err.value)
    assert "16 weights not updated from " + str(ckpts["nobias"]) in text
    assert "backbone_3d.conv1.0.conv1.bias: expected shape (16,), found absent" in text
    assert "backbone_3d.conv4.2.conv2.bias: expected shape (128,), found absent" in text
    assert "USE_BIAS" in text and "PRETRAINED_STRICT: False" in text
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())  # nothing changed


def test_reporting_loader_strict_failure_shape(ckpts, tmp_path):
    xyz = tmp_path / "xyz.pth"
    export_backbone(ckpts["res"], xyz, keep_features=["x", "y", "z"], feature_list=WAYMO_FEATURES, out=lambda _: None)
    with pytest.raises(PretrainedLoadError) as err:
        load_pretrained(TinyDetector(), xyz, logger=capture()[0])
    assert f"{FIRST_LAYER_KEY}: expected shape (16, 3, 3, 3, 5), found (16, 3, 3, 3, 3)" in str(err.value)
    assert "--keep_features" in str(err.value)


def test_reporting_loader_not_strict_loads_what_matches(ckpts):
    model = TinyDetector()
    logger, lines = capture()
    report = load_pretrained(model, ckpts["nobias"], policy="report", logger=logger)
    assert "backbone_3d: 126/142" in lines and len(report.loaded) == 127
    assert any("keep their initial values" in line for line in lines)


def test_reporting_loader_converts_spconv1(ckpts):
    model = TinyDetector()
    logger, lines = capture()
    load_pretrained(model, ckpts["spconv1"], logger=logger)
    source = ckpts["res_model"].state_dict()
    assert all(torch.equal(v, source[k]) for k, v in model.state_dict().items() if k.startswith("backbone_3d."))
    assert sum(line.startswith("Converted backbone_3d.") for line in lines) == 21
    assert not list(Path(ckpts["spconv1"]).parent.glob(".*.tmp"))


def test_plan_and_describe(ckpts):
    state = ckpts["res_model"].state_dict()
    info = describe_encoder(state)
    assert info == {"name": "VoxelResBackBone8x", "bias": True, "in_channels": 5, "layout": "krsc", "num_keys": 142}
    target = TinyDetector(backbone="VoxelBackBone8x").state_dict()
    plan = plan_transfer(target, state)
    assert plan.per_prefix(["backbone_3d"])["backbone_3d"] == (24, 72)
    assert input_channel_order(["intensity", "x", "y", "z"]) == ["x", "y", "z", "intensity"]


# --------------------------------------------------------------------------------------------- without OpenPCDet


@pytest.mark.skipif(PCDET_IMPORTABLE, reason="OpenPCDet is importable here")
def test_nothing_registered_without_openpcdet():
    assert not openpcdet.available()
    assert "not installed" in openpcdet.unavailable_reason()
    assert "BEVMAE" not in sys.modules.get("pcdet.models.detectors", EasyDict(__all__={})).__all__


@pytest.mark.skipif(PCDET_IMPORTABLE, reason="OpenPCDet is importable here")
def test_detector_config_without_openpcdet_says_how_to_install(det_tree, ckpts):
    proc = train_in_process(["--cfg_file", det_tree["centerpoint"], "--pretrained_model", ckpts["res"]])
    assert proc.returncode == 1
    assert "is a detector config. Fine-tuning needs OpenPCDet" in proc.stderr
    assert "github.com/open-mmlab/OpenPCDet" in proc.stderr and "setup.py develop" in proc.stderr


def test_hand_off_arguments(det_tree, ckpts, tmp_path, monkeypatch):
    """The command line OpenPCDet's train.py receives (no OpenPCDet needed to work it out)."""
    tools = det_tree["tools"]
    monkeypatch.chdir(tmp_path)
    cfg = EasyDict(MODEL=EasyDict(NAME="CenterPoint"))
    rel_ckpt = os.path.relpath(ckpts["res"], tmp_path)
    argv = ["--cfg_file", str(det_tree["centerpoint"]), "--pretrained_model", rel_ckpt, "--output_dir", "x",
            "--seed", "3", "--no_progress", "--local-rank=1", "--epochs", "2", "--set", "OPTIMIZATION.LR", "0.1"]
    out, pretrained, notes = openpcdet_train.openpcdet_argv(argv, cfg, det_tree["centerpoint"], tools)
    assert out == ["--cfg_file", "cfgs/waymo_models/centerpoint.yaml", "--pretrained_model", str(ckpts["res"]),
                   "--local_rank", "1", "--epochs", "2", "--set", "OPTIMIZATION.LR", "0.1"]
    assert pretrained == str(ckpts["res"]) and len(notes) == 3
    # MODEL.PRETRAINED_MODEL in the detector config becomes --pretrained_model.
    cfg.MODEL.PRETRAINED_MODEL = rel_ckpt
    out, pretrained, _ = openpcdet_train.openpcdet_argv(["--cfg_file", str(det_tree["centerpoint"])], cfg,
                                                        det_tree["centerpoint"], tools)
    assert out[-2:] == ["--pretrained_model", str(ckpts["res"])] and pretrained == str(ckpts["res"])
    cfg.MODEL.PRETRAINED_MODEL = "nowhere.pth"
    with pytest.raises(openpcdet_train.HandOffError, match="nowhere.pth: no such file"):
        openpcdet_train.openpcdet_argv([], cfg, det_tree["centerpoint"], tools)
    with pytest.raises(openpcdet_train.HandOffError, match="PRETRAINED_STRICT"):
        openpcdet_train.pretrained_strict(EasyDict(PRETRAINED_STRICT="no"))


# --------------------------------------------------------------------------------------------- 4 -> 5 features

def test_export_zero_new_features_gives_a_four_feature_checkpoint_to_a_five_feature_detector(ckpts, tmp_path):
    xyzi = tmp_path / "xyzi.pth"
    export_backbone(ckpts["res"], xyzi, keep_features=["x", "y", "z", "intensity"], feature_list=WAYMO_FEATURES,
                    out=lambda _: None)
    four = torch.load(xyzi, weights_only=True)["model_state"][FIRST_LAYER_KEY]
    assert tuple(four.shape) == (16, 3, 3, 3, 4)
    with pytest.raises(TransferError, match="add --zero_new_features"):
        export_backbone(xyzi, tmp_path / "five.pth", keep_features=WAYMO_FEATURES, out=lambda _: None)
    assert not (tmp_path / "five.pth").exists()
    lines = []
    export_backbone(xyzi, tmp_path / "five.pth", keep_features=WAYMO_FEATURES, zero_new_features=True,
                    out=lines.append)
    state = torch.load(tmp_path / "five.pth", weights_only=True)
    five = state["model_state"][FIRST_LAYER_KEY]
    assert tuple(five.shape) == (16, 3, 3, 3, 5) and state["used_feature_list"] == WAYMO_FEATURES
    # the pre-trained channels are the original ones (from the Waymo model itself), elongation's are zero
    original = ckpts["res_model"].state_dict()[FIRST_LAYER_KEY]
    assert torch.equal(five[..., :4], original[..., :4]) and not five[..., 4].any()
    # so the layer computes on x, y, z, intensity, elongation what it computed on x, y, z, intensity
    feats = torch.randn(27, 5)
    taps = feats.reshape(3, 3, 3, 5)
    np.testing.assert_allclose(torch.einsum("odhwc,dhwc->o", five, taps).numpy(),
                               torch.einsum("odhwc,dhwc->o", original[..., :4], taps[..., :4]).numpy(), rtol=1e-5)
    assert "zero-initialised input channels (not pre-trained): ['elongation']" in "\n".join(lines)


def four_feature_run(tmp_path):
    """A pre-training run folder as tools/train.py leaves it after `--set DATA_CONFIG.COLUMNS x,y,z,intensity`:
    a 4-channel checkpoint carrying its resolved config, next to the unchanged 5-feature config copy."""
    cfg = cfg_from_yaml_file(REPO / "cfgs" / "waymo" / "bevmae_pretrain.yaml")
    cfg.DATA_CONFIG.DATASET = "FolderDataset"
    cfg.DATA_CONFIG.COLUMNS = "x,y,z,intensity"
    validate_config(cfg)
    model = build_network(cfg.MODEL, num_class=3, dataset=FakeDataset(cfg))
    run = tmp_path / "run"
    (run / "ckpt").mkdir(parents=True)
    (run / "bevmae_pretrain.yaml").write_text((REPO / "cfgs" / "waymo" / "bevmae_pretrain.yaml").read_text())
    ckpt = run / "ckpt" / "checkpoint_epoch_1.pth"
    save_checkpoint(checkpoint_state(model, epoch=3, it=30, cfg=cfg), ckpt)
    return ckpt, model


def test_check_transfer_says_why_a_four_feature_checkpoint_misses_a_five_feature_detector(det_tree, tmp_path):
    ckpt, model = four_feature_run(tmp_path)
    code, text = run_check(ckpt, det_tree["centerpoint"])
    assert code == 1 and "backbone_3d: 141/142" in text
    assert (f"{FIRST_LAYER_KEY}: detector (16, 3, 3, 3, 5), checkpoint (16, 3, 3, 3, 4)  (the last dim is the number "
            "of point features: the detector feeds 5 ['x', 'y', 'z', 'intensity', 'elongation'], the checkpoint was "
            "pre-trained on 4 ['x', 'y', 'z', 'intensity'])") in text
    assert "['elongation'] has no pre-trained weights" in text
    command = (f"python tools/export_pretrained.py --ckpt {ckpt} --out backbone_5ch.pth --keep_features "
               "x,y,z,intensity,elongation --zero_new_features")
    assert command in text
    # the command it names, run from the tool, gives a checkpoint every encoder weight of the detector takes
    proc = run_python(TOOLS / "export_pretrained.py", command.split()[2:], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "pre-training features (from the checkpoint)" in proc.stdout
    code, text = run_check(tmp_path / "backbone_5ch.pth", det_tree["centerpoint"])
    assert code == 0, text
    exported = torch.load(tmp_path / "backbone_5ch.pth", weights_only=True)["model_state"][FIRST_LAYER_KEY]
    assert torch.equal(exported[..., :4], model.state_dict()[FIRST_LAYER_KEY]) and not exported[..., 4].any()


# --------------------------------------------------------------------------------------------- one planner


class HandDetector(nn.Module):
    """vfe (Linear 2->2), backbone_3d (SubMConv3d 2->4, no bias, then BatchNorm1d(4)), map_to_bev_module
    (Linear 3->2), dense_head (Linear 2->1)."""

    def __init__(self):
        import spconv.pytorch as spconv

        super().__init__()
        self.vfe = nn.Linear(2, 2)
        self.backbone_3d = nn.Sequential(spconv.SubMConv3d(2, 4, 3, bias=False, indice_key="subm"), nn.BatchNorm1d(4))
        self.map_to_bev_module = nn.Linear(3, 2)
        self.dense_head = nn.Linear(2, 1)


CONV = "backbone_3d.0.weight"
SPCONV1_CONV = torch.arange(3 * 3 * 3 * 2 * 4, dtype=torch.float32).reshape(3, 3, 3, 2, 4)  # [kD,kH,kW,in,out]


def hand_state():
    """A pre-trained checkpoint written by hand: the conv weight in spconv 1.x layout, map_to_bev_module.weight of
    another shape, no dense_head, one decoder weight the detector does not have."""
    return {
        "vfe.weight": torch.full((2, 2), 1.0), "vfe.bias": torch.full((2,), 2.0),
        CONV: SPCONV1_CONV.clone(),
        "backbone_3d.1.weight": torch.full((4,), 3.0), "backbone_3d.1.bias": torch.full((4,), 4.0),
        "backbone_3d.1.running_mean": torch.full((4,), 5.0), "backbone_3d.1.running_var": torch.full((4,), 6.0),
        "backbone_3d.1.num_batches_tracked": torch.tensor(7),
        "map_to_bev_module.weight": torch.zeros(2, 4), "map_to_bev_module.bias": torch.full((2,), 8.0),
        "bevmae_decoder.weight": torch.ones(1),
    }


def expected_conv():
    """spconv 2.x keeps [out,kD,kH,kW,in]: out-channel o, tap (d,h,w), in-channel i is the 1.x [d,h,w,i,o]."""
    out = torch.empty(4, 3, 3, 3, 2)
    for o in range(4):
        for i in range(2):
            out[o, ..., i] = SPCONV1_CONV[..., i, o]
    return out


@pytest.fixture
def no_temp_files(tmp_path, monkeypatch):
    """Fails a test that writes a temporary file or directory, or saves anything with torch."""
    temp = tmp_path / "tempdir"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))

    def refuse(*args, **kwargs):
        raise AssertionError("a weight load wrote a file")
    for name in ("mkstemp", "mkdtemp", "NamedTemporaryFile", "TemporaryFile", "TemporaryDirectory"):
        monkeypatch.setattr(tempfile, name, refuse)
    yield temp
    assert not list(temp.iterdir())


@pytest.fixture
def hand_ckpt(tmp_path):
    path = tmp_path / "hand.pth"
    save_checkpoint({"model_state": hand_state(), "version": "hand"}, path)
    return path


def assert_hand_loaded(model, vfe=True):
    state = model.state_dict()
    assert torch.equal(state[CONV], expected_conv())
    assert torch.equal(state["backbone_3d.1.running_var"], torch.full((4,), 6.0))
    assert int(state["backbone_3d.1.num_batches_tracked"]) == 7
    assert torch.equal(state["vfe.weight"], torch.full((2, 2), 1.0)) is vfe


CONVERTED_LINE = (f"Converted {CONV} from (3, 3, 3, 2, 4) to (4, 3, 3, 3, 2) "
                  "(spconv 1.x [kD,kH,kW,in,out] -> KRSC [out,kD,kH,kW,in])")
NOT_UPDATED_LINES = [
    "Not updated weight map_to_bev_module.weight: expected shape (2, 3), found (2, 4)",
    "Not updated weight dense_head.weight: expected shape (1, 2), found absent",
    "Not updated weight dense_head.bias: expected shape (1,), found absent",
    "Ignored 1 checkpoint keys not in the model: bevmae_decoder.weight",
    "==> Done (loaded 9/12)",
]


def test_detector_loader_converts_in_memory_and_reports_per_module(hand_ckpt, no_temp_files, monkeypatch):
    monkeypatch.setattr(torch, "save", lambda *a, **k: pytest.fail("the loader saved a file"))
    before = sorted(os.listdir(hand_ckpt.parent))
    model = HandDetector()
    logger, lines = capture()
    report = load_pretrained(model, hand_ckpt, logger=logger)
    assert lines == [f"==> Loading pre-trained weights from {hand_ckpt} (version: hand)",
                     "map_to_bev_module: 1/2", "dense_head: 0/2", CONVERTED_LINE, "vfe: 2/2", "backbone_3d: 6/6",
                     *NOT_UPDATED_LINES]
    assert_hand_loaded(model)
    assert report.per_prefix == {"vfe": (2, 2), "backbone_3d": (6, 6)}
    assert sorted(os.listdir(hand_ckpt.parent)) == before


def test_pretraining_loader_converts_in_memory_and_reports_every_module(hand_ckpt, no_temp_files, monkeypatch):
    monkeypatch.setattr(torch, "save", lambda *a, **k: pytest.fail("the loader saved a file"))
    model = HandDetector()
    logger, lines = capture()
    report = load_pretrained(model, hand_ckpt, policy="report", prefixes=None, logger=logger)
    assert lines == [f"==> Loading pre-trained weights from {hand_ckpt} (version: hand)", CONVERTED_LINE,
                     "vfe: 2/2", "backbone_3d: 6/6", "map_to_bev_module: 1/2", "dense_head: 0/2", *NOT_UPDATED_LINES,
                     "3 weights of vfe, backbone_3d, map_to_bev_module, dense_head keep their initial values"]
    assert_hand_loaded(model)
    assert report.mismatched == [("map_to_bev_module.weight", (2, 3), (2, 4))]
    assert report.missing == ["dense_head.weight", "dense_head.bias"]
    with pytest.raises(ValueError, match="3 weights not updated from"):
        load_pretrained(HandDetector(), hand_ckpt, policy="strict", prefixes=None, logger=logger)


def test_resume_converts_in_memory_and_stays_exact(tmp_path, no_temp_files):
    state = {k: v for k, v in hand_state().items() if not k.startswith(("bevmae_decoder", "map_to_bev_module"))}
    state.update({"map_to_bev_module.weight": torch.zeros(2, 3), "map_to_bev_module.bias": torch.zeros(2),
                  "dense_head.weight": torch.zeros(1, 2), "dense_head.bias": torch.zeros(1)})
    model = HandDetector()
    result = load_model_state(model, state, strict=True)
    assert result.missing_keys == [] and result.unexpected_keys == []
    assert_hand_loaded(model)
    del state["dense_head.bias"]
    with pytest.raises(RuntimeError, match="dense_head.bias"):
        load_model_state(HandDetector(), state, strict=True)


def test_probe_needs_every_backbone_weight_and_converts_in_memory(tmp_path, no_temp_files):
    state = hand_state()
    state["map_to_bev_module.weight"] = torch.zeros(2, 3)
    full = tmp_path / "full.pth"
    save_checkpoint({"model_state": state}, full)
    model = HandDetector()
    messages = []
    assert probe_features.load_probe_encoder(model, full, logger=messages.append) == 10
    assert messages == [f"loaded 10/10 encoder tensors from {full}"]
    assert_hand_loaded(model)

    no_vfe = tmp_path / "no_vfe.pth"  # vfe weights may be absent (a parameter-free VFE has none)
    save_checkpoint({"model_state": {k: v for k, v in state.items() if not k.startswith("vfe.")}}, no_vfe)
    model = HandDetector()
    assert probe_features.load_probe_encoder(model, no_vfe) == 8
    assert_hand_loaded(model, vfe=False)

    no_bn = tmp_path / "no_bn.pth"  # every backbone_3d weight must be there
    save_checkpoint({"model_state": {k: v for k, v in state.items() if k != "backbone_3d.1.running_var"}}, no_bn)
    with pytest.raises(probe_features.ProbeError, match=r"1 encoder weights missing and 0 of another shape") as err:
        probe_features.load_probe_encoder(HandDetector(), no_bn)
    assert "  backbone_3d.1.running_var: absent" in str(err.value)

    wrong = tmp_path / "wrong.pth"  # an encoder weight of another shape, under any of the three prefixes
    save_checkpoint({"model_state": hand_state()}, wrong)
    with pytest.raises(probe_features.ProbeError, match="0 encoder weights missing and 1 of another shape") as err:
        probe_features.load_probe_encoder(HandDetector(), wrong)
    assert "  map_to_bev_module.weight: model (2, 3), checkpoint (2, 4)" in str(err.value)


def test_detector_config_bases_resolve_from_the_base_folder_and_the_cwd_stays(det_tree, tmp_path, monkeypatch):
    from pcdet_bevmae.transfer import load_detector_config

    moved = tmp_path / "elsewhere" / "my_centerpoint.yaml"
    moved.parent.mkdir()
    moved.write_text(det_tree["centerpoint"].read_text())
    decoy = tmp_path / "cwd" / "cfgs" / "dataset_configs" / "waymo_dataset.yaml"
    decoy.parent.mkdir(parents=True)
    decoy.write_text(yaml.safe_dump({"DATASET": "Decoy", "POINT_CLOUD_RANGE": [0, 0, 0, 1, 1, 1]}))
    monkeypatch.chdir(tmp_path / "cwd")
    cfg = load_detector_config(moved, base_dir=det_tree["tools"])
    assert Path.cwd() == tmp_path / "cwd"
    monkeypatch.chdir(det_tree["tools"])      # OpenPCDet's train.py runs from its tools/ folder
    assert cfg == cfg_from_yaml_file(moved) and cfg.DATA_CONFIG.DATASET == "X"


def test_the_feature_list_flags_parse_as_columns_do():
    from pcdet_bevmae.schema import parse_columns, parse_names

    for text in ("x,y,z,intensity", " x, y ,z , intensity,", "[x, y, z, 'intensity']"):
        assert parse_names(text) == parse_columns(text) == ["x", "y", "z", "intensity"]
    assert parse_names("intensity") == ["intensity"]      # a subset (--keep_features) needs no x, y, z
