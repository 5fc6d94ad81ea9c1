"""The official BEV-MAE release as users hold it: OpenPCDet 0.5.2's checkpoint_state of the BEV_MAE model.

The file is built here from names and shapes: `model_state` with `global_step` and, under `backbone_3d.`, the 142
VoxelResBackBone8x tensors (their names and shapes checked against OpenPCDet's own table) plus the heads of the
official BEV_MAE_res module (mask_token, decoder, coor_conv, num_conv: 12 keys); `optimizer_state` with numpy
scalars, as OpenPCDet's one-cycle schedule leaves them; `epoch`, `it`, `version` 'pcdet+0.5.2+...'; written in
torch's legacy format, as OpenPCDet writes it. No feature list, config or encoder class is stored.
"""
from pathlib import Path

import numpy as np
import pytest
import torch
from easydict import EasyDict

from conftest import run_python
from pcdet_bevmae.checkpoints.files import load_checkpoint
from pcdet_bevmae.transfer import load_pretrained
from pcdet_bevmae.models import BACKBONES_3D

from test_probe import _demo_cfg, _opts, tiny_scenes  # noqa: F401 (tiny_scenes: a fixture)
from test_train_cli import train, train_args
from test_transfer import STOCK_TABLES, det_tree, run_check, table_fingerprint  # noqa: F401 (det_tree: a fixture)

REPO = Path(__file__).resolve().parents[1]
TOOLS = REPO / "tools"
WAYMO_FEATURES = ["x", "y", "z", "intensity", "elongation"]
# backbone_3d.* keys of the official BEV_MAE_res beyond the encoder: the point token (5 = MeanVFE's width), the
# 3x3 decoder conv + BatchNorm on the 256-channel BEV map, 20 points x 3 coordinates and the density head.
OFFICIAL_HEADS = {
    "mask_token": (1, 5),
    "decoder.0.weight": (256, 256, 3, 3), "decoder.0.bias": (256,),
    "decoder.1.weight": (256,), "decoder.1.bias": (256,), "decoder.1.running_mean": (256,),
    "decoder.1.running_var": (256,), "decoder.1.num_batches_tracked": (),
    "coor_conv.weight": (60, 256, 1, 1), "coor_conv.bias": (60,),
    "num_conv.weight": (1, 256, 1, 1), "num_conv.bias": (1,),
}


def official_encoder_shapes():
    encoder = BACKBONES_3D["VoxelResBackBone8x"](model_cfg=EasyDict(NAME="VoxelResBackBone8x"), input_channels=5,
                                                 grid_size=np.array([1504, 1504, 40]))
    state = encoder.state_dict()
    assert table_fingerprint(state) == STOCK_TABLES[("VoxelResBackBone8x", None)]  # OpenPCDet's names and shapes
    return {k: (tuple(v.shape), v.dtype) for k, v in state.items()}


def _tensor(shape, dtype, gen):
    if dtype == torch.int64:
        return torch.full(shape, 1234, dtype=torch.int64)
    return torch.randn(shape, generator=gen)


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    gen = torch.Generator().manual_seed(0)
    model_state = {"global_step": torch.tensor([58000])}
    for key, (shape, dtype) in official_encoder_shapes().items():
        model_state[f"backbone_3d.{key}"] = _tensor(shape, dtype, gen)
    for key, shape in OFFICIAL_HEADS.items():
        model_state[f"backbone_3d.{key}"] = _tensor(shape, torch.int64 if "num_batches" in key else None, gen)
    first = model_state["backbone_3d.conv_input.0.weight"]
    assert tuple(first.shape) == (16, 3, 3, 3, 5) and len(model_state) == 1 + 142 + 12
    optimizer_state = {"state": {0: {"step": torch.tensor(58000.0), "exp_avg": torch.zeros(3),
                                     "exp_avg_sq": torch.zeros(3)}},
                       "param_groups": [{"lr": np.float64(3e-4), "betas": (np.float64(0.9), 0.99), "eps": 1e-8,
                                         "weight_decay": 0.01, "amsgrad": False, "params": [0]}]}
    state = {"epoch": 20, "it": 58000, "model_state": model_state, "optimizer_state": optimizer_state,
             "version": "pcdet+0.5.2+1b9d70b"}
    path = tmp_path_factory.mktemp("official") / "bevmae_waymo_20ep.pth"
    torch.save(state, path, _use_new_zipfile_serialization=False)
    return path, model_state


def encoder_keys(model_state):
    return [k for k in model_state if k.startswith("backbone_3d.") and k.split(".")[1] not in
            {n.split(".")[0] for n in OFFICIAL_HEADS}]


def test_the_loader_reads_it_weights_only(official):
    path, model_state = official
    state = load_checkpoint(path)
    assert state["version"] == "pcdet+0.5.2+1b9d70b" and len(state["model_state"]) == 155
    assert len(encoder_keys(model_state)) == 142


def test_check_transfer_into_waymo_centerpoint(official, det_tree):
    code, text = run_check(official[0], det_tree["centerpoint"])
    assert code == 0, text
    assert "backbone_3d: 142/142" in text
    assert "VoxelResBackBone8x, with block biases, 5 input channels" in text


def test_pretrained_model_loads_the_encoder_and_names_the_rest(official, tmp_path):
    """Continuing pre-training from it (train.py --pretrained_model): the 142 encoder tensors load, the 12 heads are
    named as ignored (this package keeps its decoder under bevmae_decoder.)."""
    path, model_state = official
    from pcdet_bevmae.config import cfg_from_yaml_file
    from pcdet_bevmae.models import build_network
    from pcdet_bevmae.schema import validate_config

    from conftest import DetectorDataset

    cfg = validate_config(cfg_from_yaml_file(REPO / "cfgs" / "waymo" / "bevmae_pretrain.yaml"))
    model = build_network(cfg.MODEL, num_class=3, dataset=DetectorDataset(cfg))
    messages = []

    class Log:
        def info(self, msg, *args):
            messages.append(msg % args)
        warning = info

    report = load_pretrained(model, path, policy="report", prefixes=None, logger=Log())
    after = model.state_dict()
    for key in encoder_keys(model_state):
        assert torch.equal(after[key], model_state[key]), key
    assert report.per_prefix["backbone_3d"] == (142, 142)
    assert sorted(report.unexpected) == sorted(f"backbone_3d.{k}" for k in OFFICIAL_HEADS)
    text = "\n".join(messages)
    assert "Ignored 12 checkpoint keys not in the model: " in text and "backbone_3d.coor_conv.weight" in text


def test_export_pretrained_on_it(official, det_tree, tmp_path):
    path, model_state = official
    out = tmp_path / "bevmae_waymo_backbone.pth"
    proc = run_python(TOOLS / "export_pretrained.py", ["--ckpt", path, "--out", out])
    assert proc.returncode == 0, proc.stderr
    assert "a guess from the first layer's width (5 input channels" in proc.stdout
    assert "left out 13 keys: global_step (1), backbone_3d.* (12)" in proc.stdout
    assert "not the encoder's: mask_token (1), decoder.* (7), coor_conv.* (2), num_conv.* (2)" in proc.stdout
    state = torch.load(out, map_location="cpu", weights_only=True)
    assert state["used_feature_list"] == WAYMO_FEATURES and state["version"] == "pcdet+0.5.2+1b9d70b"
    assert state["encoder_class"] == "VoxelResBackBone8x" and state["config"] is None
    assert list(state["model_state"]) == encoder_keys(model_state)
    assert all(torch.equal(v, model_state[k]) for k, v in state["model_state"].items())
    code, text = run_check(out, det_tree["centerpoint"])
    assert code == 0 and "backbone_3d: 142/142" in text
    # an xyz-only detector: the first layer sliced by the (guessed) names
    xyz = tmp_path / "xyz.pth"
    proc = run_python(TOOLS / "export_pretrained.py", ["--ckpt", path, "--out", xyz, "--keep_features", "x,y,z"])
    assert proc.returncode == 0, proc.stderr
    first = torch.load(xyz, weights_only=True)["model_state"]["backbone_3d.conv_input.0.weight"]
    assert torch.equal(first, model_state["backbone_3d.conv_input.0.weight"][..., :3])


def test_probe_reads_it(official, tiny_scenes):
    """probe.py --ckpt: the frozen encoder of the probe holds the official encoder tensors."""
    from pcdet_bevmae.probe import run

    path, model_state = official
    setup = run.ProbeSetup(_demo_cfg(tiny_scenes), tiny_scenes, _opts())
    model, _ = setup.encoder(ckpt=str(path))
    state = model.state_dict()
    for key in encoder_keys(model_state):
        assert torch.equal(state[key], model_state[key]), key


def test_train_pretrained_model_command_line(official, waymo_root, tmp_path):
    """`tools/train.py --pretrained_model official.pth`: the log gives 142/142 for backbone_3d and names the 12."""
    log = train(train_args(tmp_path / "run", waymo_root, "--pretrained_model", str(official[0]), "--batch_size", "2",
                           epochs=1))
    assert "backbone_3d: 142/142" in log
    ignored = next(line for line in log.splitlines() if "Ignored 12 checkpoint keys not in the model" in line)
    assert all(f"backbone_3d.{k}" in ignored for k in OFFICIAL_HEADS)
