"""Inside OpenPCDet (run only where `pcdet` is importable): registration, pre-training with OpenPCDet's own
config loader / build_dataloader / build_network / build_optimizer / train_model (2 spawn workers), label-free
nuScenes infos, loading pre-trained weights into each stock target of issue 4's table, and the hand-off of
detector configs to OpenPCDet's training.

Run by `make test-openpcdet`: `pcdet` is an installed OpenPCDet or the source tree in $OPENPCDET_SRC, whose
compiled ops are then stubbed, in spawn-started workers too (tests/openpcdet_site/); without CUDA, `.cuda()`
returns its object unchanged (stock CenterHead calls it in its constructor).
"""
import copy
import json
import logging
import math
import os
import pickle
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

pytest.importorskip("pcdet")

from pcdet_bevmae.openpcdet import bridge as openpcdet  # noqa: E402
from pcdet_bevmae.openpcdet import train as openpcdet_train  # noqa: E402

if not openpcdet.available():
    pytest.skip(f"OpenPCDet is installed but not usable: {openpcdet.unavailable_reason()}", allow_module_level=True)

from easydict import EasyDict  # noqa: E402
from pcdet.config import cfg_from_list as opc_cfg_from_list  # noqa: E402
from pcdet.config import cfg_from_yaml_file as opc_cfg_from_yaml_file  # noqa: E402
from pcdet.datasets import build_dataloader  # noqa: E402
from pcdet.datasets.dataset import DatasetTemplate  # noqa: E402
from pcdet.datasets.processor.data_processor import DataProcessor  # noqa: E402
from pcdet.models import backbones_3d, build_network, detectors, load_data_to_gpu, model_fn_decorator  # noqa: E402
from pcdet.models.backbones_2d import map_to_bev  # noqa: E402
from pcdet.models.backbones_3d import vfe  # noqa: E402
from pcdet.models.detectors.detector3d_template import Detector3DTemplate  # noqa: E402

from pcdet_bevmae.openpcdet.bridge import check_transfer  # noqa: E402
from pcdet_bevmae.config import ConfigError, cfg_from_yaml_file  # noqa: E402
from pcdet_bevmae.demo import write_folder, write_waymo_processed  # noqa: E402
from pcdet_bevmae.checkpoints.files import checkpoint_state, save_checkpoint  # noqa: E402
from pcdet_bevmae.processor.bev_masking import MASK_OUTPUT_KEYS, bev_mae_masking  # noqa: E402
from pcdet_bevmae.transfer import PretrainedLoadError, load_pretrained  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
try:
    OPC_TOOLS = openpcdet_train.openpcdet_tools_dir()
except openpcdet_train.HandOffError as err:  # pcdet installed without its source tree
    pytest.skip(str(err), allow_module_level=True)
sys.path.insert(0, str(OPC_TOOLS))  # OpenPCDet's train_utils live in tools/
from train_utils.optimization import build_optimizer, build_scheduler  # noqa: E402
from train_utils.train_utils import train_model  # noqa: E402
from conftest import DetectorDataset, logger_with_lines  # noqa: E402

TINY_RANGE = "[-9.6,-9.6,-2,9.6,9.6,4]"
TINY_RANGE_NUS = "[-9.6,-9.6,-5,9.6,9.6,3]"

# issue 4's table: stock detector config -> (our pre-training config, OpenPCDet's `==> Done (loaded n/N)`)
TARGETS = {
    "cfgs/waymo_models/centerpoint.yaml": ("cfgs/waymo/bevmae_pretrain.yaml", "143/279"),
    "cfgs/waymo_models/centerpoint_without_resnet.yaml": ("cfgs/waymo/bevmae_pretrain_voxelnet.yaml", "73/209"),
    "cfgs/nuscenes_models/transfusion_lidar.yaml": ("cfgs/nuscenes/bevmae_transfusion_lidar.yaml", "127/307"),
    "cfgs/nuscenes_models/cbgs_voxel0075_res3d_centerpoint.yaml":
        ("cfgs/nuscenes/bevmae_cbgs_voxel0075_res3d_centerpoint.yaml", "143/558"),
    "cfgs/nuscenes_models/cbgs_voxel01_res3d_centerpoint.yaml":
        ("cfgs/nuscenes/bevmae_cbgs_voxel01_res3d_centerpoint.yaml", "143/558"),
    # KITTI's VoxelNet family: one pre-training config, 72 encoder tensors + global_step into each
    "cfgs/kitti_models/second.yaml": ("cfgs/kitti/bevmae_second.yaml", "73/163"),
    "cfgs/kitti_models/pv_rcnn.yaml": ("cfgs/kitti/bevmae_second.yaml", "73/367"),
    "cfgs/kitti_models/voxel_rcnn_car.yaml": ("cfgs/kitti/bevmae_second.yaml", "73/257"),
    "cfgs/kitti_models/second_iou.yaml": ("cfgs/kitti/bevmae_second.yaml", "73/189"),
}


FakeDataset = DetectorDataset


def opc_cfg(cfg_file, cwd, set_cfgs=()):
    """A config read by OpenPCDet's own cfg_from_yaml_file (and cfg_from_list) from `cwd`."""
    cfg = EasyDict(ROOT_DIR=Path(cwd), LOCAL_RANK=0)
    old = os.getcwd()
    os.chdir(cwd)
    try:
        opc_cfg_from_yaml_file(str(cfg_file), cfg)
        if set_cfgs:
            opc_cfg_from_list(list(set_cfgs), cfg)
    finally:
        os.chdir(old)
    return cfg


def stock_detector(cfg_rel):
    cfg = opc_cfg(cfg_rel, OPC_TOOLS)
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=FakeDataset(cfg))
    return model.eval()


def pretrained_ckpt(pretrain_rel, path, seed=0):
    """A BEV-MAE checkpoint of OpenPCDet's BEVMAE (built from its registries) with non-initial weights."""
    cfg = cfg_from_yaml_file(REPO / pretrain_rel)
    torch.manual_seed(seed)
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=FakeDataset(cfg))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
        for _, b in model.named_buffers():
            if b.is_floating_point():
                b.add_(torch.rand_like(b))
    save_checkpoint(checkpoint_state(model, epoch=1, it=1), path)
    return path, model.state_dict()


class TbRecorder:
    def __init__(self):
        self.scalars = []

    def add_scalar(self, key, value, step):
        self.scalars.append((key, float(value), step))


# --------------------------------------------------------------------------------------------- registration


def test_registration():
    assert detectors.__all__["BEVMAE"] is openpcdet.OpenPCDetBEVMAE
    assert vfe.__all__["PointTokenVFE"].__module__ == "pcdet_bevmae.models.vfe"
    assert DataProcessor.bev_mae_masking is bev_mae_masking
    for name in ("__init__", "prepare_data", "collate_batch"):
        assert getattr(DatasetTemplate.__dict__[name], "__func__", DatasetTemplate.__dict__[name]).__module__ == \
            "pcdet_bevmae.openpcdet.bridge"
    # The BEVMAE built from our config is OpenPCDet's encoder / HeightCompression plus our token VFE and decoder.
    cfg = cfg_from_yaml_file(REPO / "cfgs" / "waymo" / "bevmae_pretrain.yaml")
    model = build_network(model_cfg=cfg.MODEL, num_class=3, dataset=FakeDataset(cfg))
    assert type(model.backbone_3d) is backbones_3d.__all__["VoxelResBackBone8x"]
    assert type(model.map_to_bev_module) is map_to_bev.__all__["HeightCompression"]
    assert hasattr(model, "load_params_from_file") and hasattr(model, "load_params_with_optimizer")
    # registering twice changes nothing
    openpcdet.register()
    assert detectors.__all__["BEVMAE"] is openpcdet.OpenPCDetBEVMAE


def test_import_with_openpcdet_replaces_the_three_dataset_methods_and_nothing_else():
    """tests/test_import_side_effects.py's comparison, in a fresh interpreter where pcdet imports: of OpenPCDet's
    DatasetTemplate and Detector3DTemplate, spconv and torch, only the three documented wrappers change."""
    from test_import_side_effects import SNAPSHOT, run

    changed = {line.split(":")[0] for line in json.loads(run(SNAPSHOT, "with-pcdet"))}
    assert changed == {f"pcdet.datasets.dataset.DatasetTemplate.{name}"
                       for name in ("__init__", "prepare_data", "collate_batch")}


def test_stock_configs_take_openpcdet_paths(tmp_path):
    """A stock data config: no label-free switch, the stock gt assert, collate output identical to stock."""
    cfg = opc_cfg("cfgs/waymo_models/centerpoint.yaml", OPC_TOOLS)
    data = copy.deepcopy(cfg.DATA_CONFIG)
    assert not openpcdet.is_bevmae_data_config(data)
    data.DATA_AUGMENTOR.DISABLE_AUG_LIST = ["gt_sampling"]  # no database files here
    template = DatasetTemplate(dataset_cfg=data, class_names=cfg.CLASS_NAMES, training=True, root_path=tmp_path,
                               logger=logging.getLogger("x"))
    assert "_bevmae_label_free" not in template.__dict__
    assert template.dataset_cfg is data
    with pytest.raises(AssertionError, match="gt_boxes should be provided"):
        template.prepare_data({"points": np.zeros((10, 5), np.float32)})
    rng = np.random.default_rng(0)
    batch = [{"points": rng.random((7, 5), dtype=np.float32), "voxel_coords": rng.integers(0, 9, (4, 3)),
              "voxels": rng.random((4, 5, 5)), "voxel_num_points": np.ones(4, np.int32),
              "gt_boxes": rng.random((i + 1, 8)), "frame_id": f"f{i}"} for i in range(2)]
    stock = openpcdet._ORIGINALS["collate_batch"](copy.deepcopy(batch))
    ours = DatasetTemplate.collate_batch(copy.deepcopy(batch))
    assert stock.keys() == ours.keys()
    assert all(np.array_equal(stock[k], ours[k]) for k in stock if k != "batch_size")


def test_a_bevmae_data_config_is_validated_when_openpcdet_builds_its_dataset(tmp_path):
    """OpenPCDet's own loader path: the bridge runs the schema's data validation when the dataset is built, with
    the error naming the key, and fills the defaults into the dataset's config only."""
    cfg = opc_cfg("cfgs/waymo/bevmae_pretrain.yaml", REPO)
    data = copy.deepcopy(cfg.DATA_CONFIG)
    step = next(s for s in data.DATA_PROCESSOR if s.NAME == "bev_mae_masking")
    del step["COORD_TARGET"]
    template = DatasetTemplate(dataset_cfg=data, class_names=cfg.CLASS_NAMES, training=True, root_path=tmp_path,
                               logger=logging.getLogger("x"))
    built = next(s for s in template.dataset_cfg.DATA_PROCESSOR if s.NAME == "bev_mae_masking")
    assert built.COORD_TARGET == "isotropic" and "COORD_TARGET" not in step
    step.MASK_RATIO = 1.5
    with pytest.raises(ConfigError, match=r"MASK_RATIO = 1.5"):
        DatasetTemplate(dataset_cfg=data, class_names=cfg.CLASS_NAMES, training=True, root_path=tmp_path,
                        logger=logging.getLogger("x"))


# --------------------------------------------------------------------------------------------- pre-training


@pytest.fixture(scope="module")
def waymo_unlabelled(tmp_path_factory):
    root = tmp_path_factory.mktemp("waymo")
    write_waymo_processed(root, num_sequences=3, frames_per_sequence=2, seed=5, with_annos=False, num_beams=16,
                          azimuth_steps=512, progress=False)
    return root


def test_pretraining_through_openpcdet_train_model(waymo_unlabelled, tmp_path):
    cfg = opc_cfg("cfgs/waymo/bevmae_pretrain.yaml", REPO, [
        "DATA_CONFIG.DATA_PATH", str(waymo_unlabelled), "DATA_CONFIG.POINT_CLOUD_RANGE", TINY_RANGE,
        "DATA_CONFIG.SAMPLED_INTERVAL", "train:1,test:1"])
    logger = logging.getLogger("bridge.train")
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, dist=False, workers=2,
                                          logger=logger, training=True)
    loader.multiprocessing_context = "spawn"  # as under OpenPCDet's init_dist_pytorch
    assert loader.num_workers == 2 and loader.multiprocessing_context.get_start_method() == "spawn"
    assert len(dataset) == 4 and dataset._bevmae_label_free
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    assert isinstance(model, openpcdet.OpenPCDetBEVMAE)
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    token = model.vfe.bevmae_token.weight
    assert any(p is token for group in optimizer.param_groups for p in group["params"])
    # OpenPCDet's OneCycle divides by int(PCT_START * total) iterations: size the schedule for 5 epochs.
    scheduler, warmup = build_scheduler(optimizer, total_iters_each_epoch=len(loader), total_epochs=5,
                                        last_epoch=-1, optim_cfg=cfg.OPTIMIZATION)
    before = {k: v.detach().clone() for k, v in model.state_dict().items()}
    tb = TbRecorder()
    model.train()
    train_model(model, optimizer, loader, model_func=model_fn_decorator(), lr_scheduler=scheduler,
                optim_cfg=cfg.OPTIMIZATION, start_epoch=0, total_epochs=1, start_iter=0, rank=0, tb_log=tb,
                ckpt_save_dir=tmp_path, train_sampler=None, lr_warmup_scheduler=warmup, ckpt_save_interval=1,
                max_ckpt_save_num=2, merge_all_iters_to_one_epoch=False, logger=logger, logger_iter_interval=1,
                ckpt_save_time_interval=300, use_logger_to_record=True, show_gpu_stat=False, use_amp=False, cfg=cfg)
    losses = [v for k, v, _ in tb.scalars if k == "train/loss"]
    assert len(losses) == 2 and all(math.isfinite(v) for v in losses)
    assert any(k == "train/num_masked_cells" and v > 0 for k, v, _ in tb.scalars)
    assert not torch.equal(token.detach(), before["vfe.bevmae_token.weight"])  # the token trains
    assert not torch.equal(model.state_dict()["backbone_3d.conv_input.0.weight"],
                           before["backbone_3d.conv_input.0.weight"])
    assert int(model.global_step) == 2
    ckpt = tmp_path / "checkpoint_epoch_1.pth"
    assert ckpt.is_file()
    lines = []
    code = check_transfer(ckpt, OPC_TOOLS / "cfgs/waymo_models/centerpoint.yaml", builder="openpcdet",
                          out=lines.append)
    print("\n".join(lines))
    assert code == 0 and "backbone_3d: 142/142" in "\n".join(lines)


def test_dataset_pickles_for_spawn_workers(waymo_unlabelled):
    cfg = opc_cfg("cfgs/waymo/bevmae_pretrain.yaml", REPO, [
        "DATA_CONFIG.DATA_PATH", str(waymo_unlabelled), "DATA_CONFIG.POINT_CLOUD_RANGE", TINY_RANGE])
    dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=1, dist=False, workers=0,
                                     logger=logging.getLogger("bridge.pickle"), training=True)
    blob = pickle.dumps(dataset)
    assert b"pcdet_bevmae.processor.bev_masking" in blob  # the worker imports the plugin, which registers
    sample = pickle.loads(blob)[0]
    assert set(MASK_OUTPUT_KEYS) <= set(sample) and sample["gt_boxes"].shape == (0, 8)


def write_nuscenes(root, labelled):
    """A tiny OpenPCDet nuScenes tree: v1.0-trainval/{samples,sweeps}/LIDAR_TOP/*.pcd.bin and a 10-sweep info pkl."""
    version = root / "v1.0-trainval"
    scans = root / "scans"
    write_folder(scans, 2 * 10, seed=2, fmt="bin", num_features=5, num_beams=16, azimuth_steps=512, progress=False)
    files = sorted(scans.glob("*.bin"))
    infos = []
    for i in range(2):
        paths = []
        for j, src in enumerate(files[i * 10:(i + 1) * 10]):
            rel = Path("samples" if j == 0 else "sweeps") / "LIDAR_TOP" / f"s{i}_{j}.pcd.bin"
            (version / rel).parent.mkdir(parents=True, exist_ok=True)
            (version / rel).write_bytes(src.read_bytes())
            paths.append(rel.as_posix())
        info = {"lidar_path": paths[0], "token": f"tok{i}",
                "sweeps": [{"lidar_path": p, "transform_matrix": np.eye(4), "time_lag": 0.05 * (k + 1)}
                           for k, p in enumerate(paths[1:])]}
        if labelled:
            info.update(gt_boxes=np.array([[1.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.1, 0.0, 0.0]]), gt_names=np.array(["car"]),
                        num_lidar_pts=np.array([50]))
        infos.append(info)
    with open(version / "nuscenes_infos_10sweeps_train.pkl", "wb") as f:
        pickle.dump(infos, f)
    return root


@pytest.mark.parametrize("labelled", [False, True])
def test_nuscenes_pretraining_batch(tmp_path, labelled):
    root = write_nuscenes(tmp_path, labelled)
    cfg = opc_cfg("cfgs/nuscenes/bevmae_transfusion_lidar.yaml", REPO, [
        "DATA_CONFIG.DATA_PATH", str(root), "DATA_CONFIG.POINT_CLOUD_RANGE", TINY_RANGE_NUS])
    if labelled:  # stock-style label parts are switched off for BEV-MAE configs
        cfg.DATA_CONFIG.BALANCED_RESAMPLING = True
        cfg.DATA_CONFIG.DATA_AUGMENTOR.DISABLE_AUG_LIST = ["placeholder"]
        cfg.DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST.insert(0, EasyDict(NAME="gt_sampling"))
    logger, lines = logger_with_lines(f"nus{labelled}")
    dataset, loader, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=2, dist=False, workers=2,
                                          logger=logger, training=True)
    loader.multiprocessing_context = "spawn"  # as under OpenPCDet's init_dist_pytorch
    assert len(dataset) == 2
    batch = next(iter(loader))
    assert batch["points"].shape[1] == 1 + 5 and batch["voxels"].shape[1:] == (10, 5)
    assert batch["gt_boxes"].shape[:2] == ((2, 1) if labelled else (2, 0))
    assert set(MASK_OUTPUT_KEYS) <= set(batch)
    assert batch["bev_mask_cells"].shape[1] == 3 and batch["bev_mask_point_cell"].max() < len(batch["bev_mask_cells"])
    if labelled:
        assert any("gt_sampling disabled" in line for line in lines)
        assert any("BALANCED_RESAMPLING" in line for line in lines)
    model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    assert "backbone_3d.conv1.0.conv1.bias" not in model.state_dict()  # USE_BIAS: False
    model.train()
    load_data_to_gpu(batch)  # every ndarray -> float32, index arrays included
    ret, tb, _ = model(batch)
    assert math.isfinite(ret["loss"].item()) and tb["num_masked_cells"] > 0


# --------------------------------------------------------------------------------------------- stock targets


@pytest.fixture(scope="module")
def target_ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("targets")
    return {pre: pretrained_ckpt(pre, root / (Path(pre).stem + ".pth")) for pre, _ in TARGETS.values()}


@pytest.mark.parametrize("target", list(TARGETS))
def test_loading_into_stock_target(target, target_ckpts):
    pre, stock_done = TARGETS[target]
    ckpt, source = target_ckpts[pre]

    model = stock_detector(target)
    initial = {k: v.clone() for k, v in model.state_dict().items() if k.startswith("backbone_3d.")}
    logger, lines = logger_with_lines("stock")
    model.load_params_from_file(filename=str(ckpt), logger=logger, to_cpu=True)  # OpenPCDet's own loader
    done = [line for line in lines if line.startswith("==> Done")]
    print(f"{target} <- {pre}\n  OpenPCDet load_params_from_file: {done[0]}")
    assert done == [f"==> Done (loaded {stock_done})"]
    backbone = {k: v for k, v in model.state_dict().items() if k.startswith("backbone_3d.")}
    assert backbone.keys() == initial.keys() and len(backbone) in (72, 126, 142)
    assert all(torch.equal(v, source[k]) for k, v in backbone.items())
    # every float encoder tensor was updated: none still holds the detector's own initial value
    assert all(not torch.equal(v, initial[k]) for k, v in backbone.items() if v.is_floating_point())

    model = stock_detector(target)
    logger, lines = logger_with_lines("ours")
    load_pretrained(model, ckpt, logger=logger)
    report = [line for line in lines if ":" in line and "/" in line and " " not in line.split(":")[0]]
    print("  reporting loader: " + "; ".join(report) + "; " + lines[-1])
    assert lines[-1] == f"==> Done (loaded {stock_done})"
    assert f"backbone_3d: {len(backbone)}/{len(backbone)}" in lines
    assert all(torch.equal(v, source[k]) for k, v in model.state_dict().items() if k.startswith("backbone_3d."))

    out = []
    assert check_transfer(ckpt, OPC_TOOLS / target, builder="openpcdet", out=out.append) == 0, "\n".join(out)


def test_wrong_layout_is_silent_in_openpcdet_and_loud_here(target_ckpts):
    ckpt, _ = target_ckpts["cfgs/waymo/bevmae_pretrain.yaml"]  # Res encoder -> VoxelBackBone8x detector
    model = stock_detector("cfgs/waymo_models/centerpoint_without_resnet.yaml")
    logger, lines = logger_with_lines("silent")
    model.load_params_from_file(filename=str(ckpt), logger=logger, to_cpu=True)
    print("OpenPCDet, Res checkpoint into centerpoint_without_resnet:", lines[-1])
    assert lines[-1] == "==> Done (loaded 25/209)"
    with pytest.raises(PretrainedLoadError, match="48 weights not updated") as err:
        load_pretrained(stock_detector("cfgs/waymo_models/centerpoint_without_resnet.yaml"), ckpt,
                             logger=logger_with_lines("loud")[0])
    assert "backbone_3d.conv1.0.0.weight: expected shape (16, 3, 3, 3, 16), found absent" in str(err.value)


# --------------------------------------------------------------------------------------------- hand-off

FAKE_TRAIN = '''
import argparse, logging, sys
import numpy as np
from pcdet.config import cfg, cfg_from_yaml_file
from pcdet.models import build_network
parser = argparse.ArgumentParser()
parser.add_argument("--cfg_file"); parser.add_argument("--pretrained_model"); parser.add_argument("--epochs")
args = parser.parse_args()
cfg_from_yaml_file(args.cfg_file, cfg)   # relative to tools/, as in OpenPCDet
sys.modules["__bridge_test__"].ARGV = sys.argv[1:]
model = build_network(model_cfg=cfg.MODEL, num_class=len(cfg.CLASS_NAMES),
                      dataset=sys.modules["__bridge_test__"].FakeDataset(cfg))
logger = sys.modules["__bridge_test__"].LOGGER
model.load_params_from_file(filename=args.pretrained_model, to_cpu=False, logger=logger)
'''


@pytest.fixture
def fake_train(tmp_path, monkeypatch):
    """OpenPCDet's train.py reduced to what the hand-off changes: config from tools/, build, pretrained load."""
    script = tmp_path / "fake_train.py"
    script.write_text(FAKE_TRAIN)
    holder = type(sys)("__bridge_test__")
    holder.FakeDataset = FakeDataset
    holder.LOGGER, holder.LINES = logger_with_lines("handoff")
    monkeypatch.setitem(sys.modules, "__bridge_test__", holder)
    return script, holder


def detector_cfg_file(tmp_path, target, **model_keys):
    raw = yaml.safe_load((OPC_TOOLS / target).read_text())
    raw["MODEL"].update(model_keys)
    path = tmp_path / Path(target).name
    path.write_text(yaml.safe_dump(raw))
    return path


def test_hand_off_loads_pretrained_model_from_config(fake_train, target_ckpts, tmp_path):
    script, holder = fake_train
    ckpt, source = target_ckpts["cfgs/waymo/bevmae_pretrain.yaml"]
    path = detector_cfg_file(tmp_path, "cfgs/waymo_models/centerpoint.yaml", PRETRAINED_MODEL=str(ckpt))
    cfg = cfg_from_yaml_file(path)
    stock_loader = Detector3DTemplate.load_params_from_file
    out = []
    assert openpcdet_train.hand_off(cfg, path, argv=["--cfg_file", str(path), "--epochs", "1", "--output_dir", "x"],
                                    tools_dir=OPC_TOOLS, script=script, out=out.append) == 0
    assert holder.ARGV == ["--cfg_file", str(path.resolve()), "--epochs", "1", "--pretrained_model", str(ckpt)]
    print("\n".join(out + holder.LINES[:4] + holder.LINES[-1:]))
    assert "backbone_3d: 142/142" in holder.LINES and holder.LINES[-1] == "==> Done (loaded 143/279)"
    assert any("--output_dir is not passed on" in line for line in out)
    assert Detector3DTemplate.load_params_from_file is stock_loader  # only for the hand-off


def test_hand_off_strict_failure_and_opt_out(fake_train, target_ckpts, tmp_path):
    script, holder = fake_train
    ckpt, _ = target_ckpts["cfgs/nuscenes/bevmae_transfusion_lidar.yaml"]  # no biases -> CenterPoint (biases)
    target = "cfgs/nuscenes_models/cbgs_voxel0075_res3d_centerpoint.yaml"
    path = detector_cfg_file(tmp_path, target)
    cfg = cfg_from_yaml_file(path)
    with pytest.raises(PretrainedLoadError, match="16 weights not updated") as err:
        openpcdet_train.hand_off(cfg, path, argv=["--cfg_file", str(path), "--pretrained_model", str(ckpt)],
                                 tools_dir=OPC_TOOLS, script=script, out=lambda _: None)
    assert "backbone_3d.conv1.0.conv1.bias: expected shape (16,), found absent" in str(err.value)
    path = detector_cfg_file(tmp_path, target, PRETRAINED_STRICT=False)
    cfg = cfg_from_yaml_file(path)
    openpcdet_train.hand_off(cfg, path, argv=["--cfg_file", str(path), "--pretrained_model", str(ckpt)],
                             tools_dir=OPC_TOOLS, script=script, out=lambda _: None)
    assert "backbone_3d: 126/142" in holder.LINES and "==> Done (loaded 127/558)" in holder.LINES
    assert holder.LINES[-1] == "16 weights of backbone_3d keep their initial values"  # MeanVFE has none


@pytest.mark.parametrize("tool", ["finetune.py", "train.py"])
def test_tools_finetune_py_hands_off_as_tools_train_py_does(tool, fake_train, target_ckpts, tmp_path, monkeypatch,
                                                            capsys):
    """Both entries, run as scripts, give OpenPCDet's train.py (here the reduced one) the same command line and
    load the weights through the reporting loader; exit code 0."""
    script, holder = fake_train
    ckpt, _ = target_ckpts["cfgs/waymo/bevmae_pretrain.yaml"]
    path = detector_cfg_file(tmp_path, "cfgs/waymo_models/centerpoint.yaml")
    ran = []
    real_run = openpcdet_train.run_openpcdet_script

    def run_script(tools_dir, argv, script_name="train.py"):
        ran.append((Path(tools_dir), script_name))
        real_run(tools_dir, argv, script)

    monkeypatch.setattr(openpcdet_train, "run_openpcdet_script", run_script)
    monkeypatch.setattr(sys, "argv", [str(REPO / "tools" / tool), "--cfg_file", str(path), "--pretrained_model",
                                      str(ckpt), "--epochs", "1", "--seed", "3"])
    with pytest.raises(SystemExit) as stop:
        runpy.run_path(str(REPO / "tools" / tool), run_name="__main__")
    assert stop.value.code == 0
    assert ran == [(OPC_TOOLS, "train.py")]
    assert holder.ARGV == ["--cfg_file", str(path.resolve()), "--pretrained_model", str(ckpt), "--epochs", "1"]
    assert "backbone_3d: 142/142" in holder.LINES and holder.LINES[-1] == "==> Done (loaded 143/279)"
    printed = capsys.readouterr().out
    assert f"handing it to OpenPCDet's {OPC_TOOLS / 'train.py'}" in printed
    assert "--seed is not passed on" in printed
