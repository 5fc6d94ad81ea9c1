"""Inside OpenPCDet, continued: OpenPCDet's config loader on every shipped pre-training config, OpenPCDet's
adam_onecycle optimizer on a fixed batch, the fine-tune hand-off through tools/train.py into OpenPCDet's own
tools/train.py for a few iterations, stock detectors' batches with and without the plugin imported, and
OpenPCDet's own KittiDataset pre-training from the KITTI config.

Run by `make test-openpcdet` (see tests/openpcdet_site/openpcdet_env.py for where `pcdet` comes from).
"""
import copy
import logging
import math
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

pytest.importorskip("pcdet")

from test_openpcdet_bridge import (OPC_TOOLS, REPO, FakeDataset, TbRecorder, opc_cfg,  # noqa: E402
                                   pretrained_ckpt, write_nuscenes)

import pcdet.config  # noqa: E402
from pcdet.datasets import build_dataloader  # noqa: E402
from pcdet.models import build_network, model_fn_decorator  # noqa: E402
from train_utils import train_utils as opc_train_utils  # noqa: E402  (OpenPCDet's tools/, on sys.path)
from train_utils.optimization import build_optimizer, build_scheduler  # noqa: E402

from pcdet_bevmae.openpcdet import bridge as openpcdet  # noqa: E402
from pcdet_bevmae.config import cfg_from_yaml_file  # noqa: E402
from pcdet_bevmae.demo import write_waymo_processed  # noqa: E402
from pcdet_bevmae.engine import train_cli  # noqa: E402

PRETRAIN_CFGS = sorted(p.relative_to(REPO).as_posix() for p in (REPO / "cfgs").rglob("*.yaml")
                       if "dataset_configs" not in p.parts)


def _without_base_keys(node):
    if isinstance(node, dict):
        return {k: _without_base_keys(v) for k, v in node.items() if k != "_BASE_CONFIG_"}
    if isinstance(node, list):
        return [_without_base_keys(v) for v in node]
    return node


# --------------------------------------------------------------------------------------------- configs


def test_every_pretraining_config_is_found():
    assert len(PRETRAIN_CFGS) >= 7 and "cfgs/waymo/bevmae_pretrain.yaml" in PRETRAIN_CFGS


@pytest.mark.parametrize("rel", PRETRAIN_CFGS)
def test_openpcdet_config_loader_reads_the_shipped_config(rel):
    """OpenPCDet's cfg_from_yaml_file (from the repo root, as the README says) gives the config our loader gives,
    and OpenPCDet builds the network it names."""
    theirs = opc_cfg(rel, REPO)
    ours = cfg_from_yaml_file(REPO / rel)
    assert _without_base_keys(theirs) == {**_without_base_keys(ours), "ROOT_DIR": REPO, "LOCAL_RANK": 0}
    assert theirs.MODEL.NAME in ("BEVMAE", "VoxelMAE")
    assert theirs.DATA_CONFIG.DATASET
    steps = [s.NAME for s in theirs.DATA_CONFIG.DATA_PROCESSOR]
    assert steps[-1] in ("bev_mae_masking", "voxel_mae_masking")
    if theirs.MODEL.NAME == "BEVMAE":
        model = build_network(model_cfg=theirs.MODEL, num_class=len(theirs.CLASS_NAMES), dataset=FakeDataset(theirs))
        assert isinstance(model, openpcdet.OpenPCDetBEVMAE)
        assert type(model.backbone_3d).__name__ == theirs.MODEL.BACKBONE_3D.NAME
        assert type(model.backbone_3d).__module__.startswith("pcdet.models.backbones_3d")


# --------------------------------------------------------------------------------------------- optimizer


@pytest.fixture(scope="module")
def waymo_labelled(tmp_path_factory):
    root = tmp_path_factory.mktemp("waymo_labelled")
    write_waymo_processed(root, num_sequences=4, frames_per_sequence=2, seed=11, with_annos=True, num_beams=16,
                          azimuth_steps=512, progress=False)
    return root


def test_adam_onecycle_lowers_the_loss_of_a_fixed_batch(waymo_labelled):
    """OpenPCDet's build_optimizer / build_scheduler (adam_onecycle) on the BEVMAE that OpenPCDet builds from our
    config: eight steps on one batch lower its loss, and the point token is among what they train."""
    cfg = opc_cfg("cfgs/waymo/bevmae_pretrain.yaml", REPO, [
        "DATA_CONFIG.DATA_PATH", str(waymo_labelled), "DATA_CONFIG.POINT_CLOUD_RANGE", "[-9.6,-9.6,-2,9.6,9.6,4]",
        "DATA_CONFIG.SAMPLED_INTERVAL", "train:1,test:1", "OPTIMIZATION.LR", "0.003"])
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, dist=False, workers=0,
                                          logger=logging.getLogger("pipeline.opt"), training=True)
    batch = next(iter(loader))
    torch.manual_seed(0)
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset).train()
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    token = model.vfe.bevmae_token.weight
    assert sum(p is token for g in optimizer.param_groups for p in g["params"]) == 1
    steps = 8
    scheduler, _ = build_scheduler(optimizer, total_iters_each_epoch=steps, total_epochs=1, last_epoch=-1,
                                   optim_cfg=cfg.OPTIMIZATION)
    token_before = token.detach().clone()
    model_func = model_fn_decorator()
    losses = []
    for it in range(steps):
        scheduler.step(it, 0)
        optimizer.zero_grad()
        loss, _, _ = model_func(model, copy.deepcopy(batch))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.OPTIMIZATION.GRAD_NORM_CLIP)
        optimizer.step()
        losses.append(loss.item())
    print("BEVMAE loss on one batch, adam_onecycle:", " ".join(f"{v:.4f}" for v in losses))
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < 0.9 * losses[0]
    assert not torch.equal(token.detach(), token_before)
    assert int(model.global_step) == steps


# --------------------------------------------------------------------------------------------- fine-tuning


class _TrainingDone(Exception):
    """Raised after OpenPCDet's train_model returns: its train.py would evaluate next (CUDA NMS, Waymo metrics)."""


def tiny_centerpoint_cfg(tmp_path, waymo_labelled, pretrained):
    """OpenPCDet's waymo_models/centerpoint.yaml on the test's frames (+-25.6 m, no gt database), naming
    MODEL.PRETRAINED_MODEL."""
    raw = yaml.safe_load((OPC_TOOLS / "cfgs/waymo_models/centerpoint.yaml").read_text())
    raw["DATA_CONFIG"] = {
        "_BASE_CONFIG_": str(OPC_TOOLS / "cfgs/dataset_configs/waymo_dataset.yaml"),
        "DATA_PATH": str(waymo_labelled),
        "POINT_CLOUD_RANGE": [-25.6, -25.6, -2, 25.6, 25.6, 4],
        "SAMPLED_INTERVAL": {"train": 1, "test": 1},
        "DATA_AUGMENTOR": {"DISABLE_AUG_LIST": ["placeholder", "gt_sampling"]},  # no database files here
    }
    raw["MODEL"]["PRETRAINED_MODEL"] = str(pretrained)
    cfg_file = tmp_path / "centerpoint_tiny.yaml"
    cfg_file.write_text(yaml.safe_dump(raw))
    return cfg_file


TRAIN_ARGS = ["--batch_size", "2", "--epochs", "1", "--workers", "0", "--extra_tag", "handoff", "--wo_gpu_stat",
              "--logger_iter_interval", "1"]


def test_finetune_through_tools_train_into_openpcdet_train_py(waymo_labelled, tmp_path, monkeypatch):
    """tools/train.py with a stock detector config naming MODEL.PRETRAINED_MODEL runs OpenPCDet's own
    tools/train.py: the encoder starts from the checkpoint (all 142 weights), three iterations train it, and
    OpenPCDet writes its checkpoint."""
    ckpt, source = pretrained_ckpt("cfgs/waymo/bevmae_pretrain.yaml", tmp_path / "bevmae.pth", seed=3)
    cfg_file = tiny_centerpoint_cfg(tmp_path, waymo_labelled, ckpt)

    seen = {}
    real_train_model = opc_train_utils.train_model

    def train_model(model, *args, **kwargs):
        seen["start"] = {k: v.detach().clone() for k, v in model.state_dict().items()}
        tb = TbRecorder()
        kwargs["tb_log"] = tb
        real_train_model(model, *args, **kwargs)
        seen.update(model=model, end=model.state_dict(), scalars=tb.scalars, ckpt_dir=Path(kwargs["ckpt_save_dir"]))
        raise _TrainingDone

    monkeypatch.setattr(opc_train_utils, "train_model", train_model)
    # output/ goes under ROOT_DIR (the read-only tree otherwise); conftest restores OpenPCDet's global cfg
    pcdet.config.cfg.ROOT_DIR = tmp_path
    with pytest.raises(_TrainingDone):
        train_cli.main(["--cfg_file", str(cfg_file)] + TRAIN_ARGS)

    model = seen["model"]
    assert type(model).__name__ == "CenterPoint"
    backbone = [k for k in seen["start"] if k.startswith("backbone_3d.")]
    assert len(backbone) == 142
    assert all(torch.equal(seen["start"][k], source[k]) for k in backbone)  # every encoder weight from the ckpt
    losses = [v for k, v, _ in seen["scalars"] if k == "train/loss"]
    assert len(losses) == 3 and all(math.isfinite(v) for v in losses)  # 6 training frames, batch 2
    assert int(model.global_step) == 3
    changed = [k for k in backbone if seen["start"][k].is_floating_point()
               and not torch.equal(seen["start"][k], seen["end"][k])]
    assert len(changed) > 100  # fine-tuning moved the encoder
    written = torch.load(seen["ckpt_dir"] / "checkpoint_epoch_1.pth", map_location="cpu", weights_only=False)
    assert all(torch.equal(written["model_state"][k], seen["end"][k].cpu()) for k in seen["end"])
    logs = list(seen["ckpt_dir"].parent.glob("train_*.log"))
    assert len(logs) == 1
    log = logs[0].read_text()
    print("\n".join(line for line in log.splitlines() if "loaded" in line or "backbone_3d:" in line))
    assert "backbone_3d: 142/142" in log and "==> Done (loaded 143/279)" in log


def test_finetune_with_a_mismatched_encoder_stops_before_training(waymo_labelled, tmp_path, monkeypatch):
    """The same hand-off with a checkpoint whose encoder lacks the biases CenterPoint's has (the TransFusion-L
    pre-training): a one-line error naming the weights, and OpenPCDet's training never starts."""
    ckpt, _ = pretrained_ckpt("cfgs/nuscenes/bevmae_transfusion_lidar.yaml", tmp_path / "nobias.pth")
    cfg_file = tiny_centerpoint_cfg(tmp_path, waymo_labelled, ckpt)
    started = []
    monkeypatch.setattr(opc_train_utils, "train_model", lambda *a, **k: started.append(1))
    pcdet.config.cfg.ROOT_DIR = tmp_path
    with pytest.raises(SystemExit) as stop:
        train_cli.main(["--cfg_file", str(cfg_file)] + TRAIN_ARGS)
    message = str(stop.value)
    print(message.splitlines()[0])
    assert message.startswith(f"{cfg_file}: ") and "16 weights not updated" in message
    assert "backbone_3d.conv1.0.conv1.bias: expected shape (16,), found absent" in message
    assert not started


# --------------------------------------------------------------------------------------------- stock configs

STOCK_BATCHES = r'''
import pickle, sys
import numpy as np
import torch
cfg_file, data_path, out, with_plugin = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4] == "1"
if with_plugin:
    import pcdet_bevmae  # noqa: F401
import logging, os
from easydict import EasyDict
from pcdet.config import cfg_from_yaml_file
from pcdet.datasets import build_dataloader
from pcdet.datasets.dataset import DatasetTemplate
cfg = EasyDict()
os.chdir(os.path.dirname(os.path.dirname(os.path.dirname(cfg_file))))  # tools/, as OpenPCDet configs expect
cfg_from_yaml_file(cfg_file, cfg)
cfg.DATA_CONFIG.DATA_PATH = data_path
cfg.DATA_CONFIG.POINT_CLOUD_RANGE = [-25.6, -25.6, -5, 25.6, 25.6, 3] if "nuscenes" in cfg_file else \
    [-25.6, -25.6, -2, 25.6, 25.6, 4]
cfg.DATA_CONFIG.SAMPLED_INTERVAL = EasyDict(train=1, test=1)
cfg.DATA_CONFIG.DATA_AUGMENTOR.DISABLE_AUG_LIST = ["placeholder", "gt_sampling"]
cfg.DATA_CONFIG.BALANCED_RESAMPLING = False  # (CBGS divides by every class's count: one class here)
np.random.seed(7)
torch.manual_seed(7)
_, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, dist=False, workers=0,
                                logger=logging.getLogger("stock"), training=True)
batches = [batch for _, batch in zip(range(2), loader)]
plugin = "pcdet_bevmae" in sys.modules and DatasetTemplate.collate_batch.__module__ == "pcdet_bevmae.openpcdet.bridge"
with open(out, "wb") as f:
    pickle.dump({"plugin": plugin, "batches": batches}, f)
'''


def _equal(a, b):
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and (
            np.array_equal(a, b) if a.dtype != object else all(_equal(x, y) for x, y in zip(a.ravel(), b.ravel())))
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and a == b


def _stock_batches(tmp_path, cfg_rel, data_path, with_plugin):
    script = tmp_path / "stock_batches.py"
    script.write_text(STOCK_BATCHES)
    out = tmp_path / f"batches_{int(with_plugin)}.pkl"
    run = subprocess.run([sys.executable, str(script), str(OPC_TOOLS / cfg_rel), str(data_path), str(out),
                          str(int(with_plugin))], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr[-3000:]
    with open(out, "rb") as f:
        return pickle.load(f)


@pytest.mark.parametrize("cfg_rel", ["cfgs/waymo_models/centerpoint.yaml",
                                     "cfgs/nuscenes_models/transfusion_lidar.yaml"])
def test_stock_detector_batches_are_unchanged_by_the_plugin(cfg_rel, waymo_labelled, tmp_path):
    """The same stock detector config, data and seeds, in two fresh interpreters, one with `import pcdet_bevmae`
    first: the augmented, voxelized, collated batches are identical."""
    data = waymo_labelled if "waymo" in cfg_rel else write_nuscenes(tmp_path / "nus", labelled=True)
    without = _stock_batches(tmp_path, cfg_rel, data, with_plugin=False)
    with_ = _stock_batches(tmp_path, cfg_rel, data, with_plugin=True)
    assert not without["plugin"] and with_["plugin"]
    assert len(without["batches"]) == (2 if "waymo" in cfg_rel else 1) == len(with_["batches"])
    for batch in without["batches"]:
        assert batch["voxels"].shape[0] > 100 and batch["gt_boxes"].shape[0] == 2
        assert not any(k.startswith("bev_mask") for k in batch)
    for a, b in zip(without["batches"], with_["batches"]):
        differ = sorted(k for k in a.keys() | b.keys() if k not in a or k not in b or not _equal(a[k], b[k]))
        assert not differ, f"batch keys that differ once pcdet_bevmae is imported: {differ}"


# --------------------------------------------------------------------------------------------- KITTI


def test_openpcdets_kitti_dataset_pretrains_from_the_kitti_config(tmp_path):
    """OpenPCDet's own KittiDataset reads cfgs/kitti/bevmae_second.yaml label-free from its infos (which it needs;
    this package's reader does not): the hand-placed frame of tests/test_kitti.py keeps, by OpenPCDet's own
    FOV_POINTS_ONLY with the info's 300 x 1000 image, the same points A, B, D, G, and the batch is masked."""
    from test_kitti import FOV_KEPT, write_tree

    root = write_tree(tmp_path / "kitti")
    info = {"point_cloud": {"num_features": 4, "lidar_idx": "000000"},
            "image": {"image_idx": "000000", "image_shape": np.array([300, 1000])}}
    with open(root / "kitti_infos_train.pkl", "wb") as f:
        pickle.dump([info], f)
    cfg = opc_cfg("cfgs/kitti/bevmae_second.yaml", REPO, ["DATA_CONFIG.DATA_PATH", str(root)])
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                          logger=logging.getLogger("pipeline.kitti"), training=True)
    assert type(dataset).__module__ == "pcdet.datasets.kitti.kitti_dataset" and len(dataset) == 1
    batch = next(iter(loader))
    assert sorted(np.round(batch["points"][:, 4] * 10).astype(int).tolist()) == [k + 1 for k in FOV_KEPT]
    assert batch["gt_boxes"].shape[1] == 0 and len(batch["voxel_masked"]) == len(batch["voxel_coords"]) == 4
    assert batch["bev_mask_cells"].shape[0] > 0
