"""The bridge into OpenPCDet, and the only module of the project that imports `pcdet`.

`import pcdet_bevmae` calls `register_if_available()`. When `pcdet` is importable, this adds the following
to a stock OpenPCDet (master, 0.6) without editing its files, so that OpenPCDet's own config loader,
`build_dataloader`, `build_network`, `build_optimizer` and `train_model` pre-train from this project's configs:

| part | where it goes |
|---|---|
| `BEVMAE` detector: OpenPCDet's own VFE / encoder / map-to-BEV classes from its registries, plus our decoder | `pcdet.models.detectors.__all__['BEVMAE']` |
| `PointTokenVFE` | `pcdet.models.backbones_3d.vfe.__all__` |
| the `bev_mae_masking` and `voxel_mae_masking` steps (module-level functions: their partials pickle into spawn-started workers) | `DataProcessor.bev_mae_masking`, `.voxel_mae_masking` |
| the sample's identity (seed, epoch, index) for the masking streams (`sample_identity.py`) | the dataset class's `__getitem__`, for BEV-MAE data configs |
| collate of the masking outputs, around the stock collate | `DatasetTemplate.collate_batch` |
| label-free pre-training: no gt assert, no empty-box resampling, gt_sampling and CBGS off | `DatasetTemplate.__init__` / `prepare_data` |

The three `DatasetTemplate` methods, and the `__getitem__` of a dataset class once it is built from a BEV-MAE
config, are the only stock code replaced, and only because OpenPCDet has no registry for them: every dataset class (Waymo, nuScenes, a user's own) inherits them, and pre-training must
reach all of them. Stock `prepare_data` asserts boxes and re-samples a frame with none (a label-free scan has
none), `__init__` builds gt_sampling and CBGS from labels, and the stock collate stacks every key, which the
ragged masking outputs (per-sample cell lists) are not. Each wrapper calls the stock method unchanged unless
the data config is a BEV-MAE one, i.e. its DATA_PROCESSOR lists a masking step; so every other config (every
stock detector) takes OpenPCDet's own code paths, and its batches are identical with and without
`import pcdet_bevmae` (tests/test_openpcdet_stock_batches.py, tests/test_openpcdet_pipeline.py). Without `pcdet`
nothing is registered and nothing fails; if `pcdet` is there but does not import (e.g. CUDA ops not built), a
warning says why.

Note: OpenPCDet's `load_data_to_gpu` turns every ndarray into float32, index arrays included; the BEV-MAE
modules cast `voxel_masked`, `bev_mask_cells` and `bev_mask_point_cell` back with `.bool()` / `.long()`
(exact below 2**24 indices).
"""
import copy
import importlib.util
import logging
import os
import warnings
from pathlib import Path

import numpy as np

from ..defaults import MASKING_STEPS
from ..schema import validate_data_config

_LOG = logging.getLogger(__name__)
_STATE = {"registered": False, "error": None}
_ORIGINALS = {}
_MARK = "__bevmae_original__"

OpenPCDetBEVMAE = None  # the detector class, created by register()


def register_if_available():
    """Register into OpenPCDet when `pcdet` is importable; never raises. Returns whether it is registered."""
    if _STATE["registered"]:
        return True
    if importlib.util.find_spec("pcdet") is None:
        _STATE["error"] = "pcdet is not installed (OpenPCDet: github.com/open-mmlab/OpenPCDet)"
        return False
    try:
        register()
    except Exception as err:  # a broken OpenPCDet install must not break `import pcdet_bevmae`
        _STATE["error"] = f"importing OpenPCDet failed: {type(err).__name__}: {err}"
        warnings.warn(f"pcdet_bevmae: pcdet is installed but {_STATE['error']}; BEV-MAE is not registered in "
                      "OpenPCDet", RuntimeWarning, stacklevel=2)
        return False
    return True


def pcdet_package_dir():
    """The folder of the importable `pcdet` package (OpenPCDet's tools/ is next to it in a source tree), or None
    when `import pcdet` fails."""
    try:
        import pcdet
    except ImportError:
        return None
    return Path(pcdet.__file__).resolve().parent


def pcdet_importable():
    """Whether `import pcdet` succeeds (OpenPCDet installed, or its source tree on the path)."""
    return pcdet_package_dir() is not None


def available():
    """Whether the bridge is registered (OpenPCDet importable and working)."""
    return _STATE["registered"] or register_if_available()


def unavailable_reason():
    return None if available() else _STATE["error"]


def register():
    """Idempotent. Raises ImportError (or what OpenPCDet raises) when pcdet cannot be imported."""
    if _STATE["registered"]:
        return
    global OpenPCDetBEVMAE
    from pcdet.datasets.dataset import DatasetTemplate
    from pcdet.datasets.processor.data_processor import DataProcessor
    from pcdet.models import detectors
    from pcdet.models.backbones_3d import vfe

    from ..models import PointTokenVFE
    from ..processor.bev_masking import bev_mae_masking
    from ..processor.voxel_masking import voxel_mae_masking

    OpenPCDetBEVMAE = _detector_class()
    vfe.__all__["PointTokenVFE"] = PointTokenVFE
    detectors.__all__["BEVMAE"] = OpenPCDetBEVMAE
    DataProcessor.bev_mae_masking = bev_mae_masking
    DataProcessor.voxel_mae_masking = voxel_mae_masking
    _install(DatasetTemplate, "__init__", _dataset_init)
    _install(DatasetTemplate, "prepare_data", _prepare_data)
    _install(DatasetTemplate, "collate_batch", _collate_batch)
    _STATE.update(registered=True, error=None)


def encoder_registries():
    """OpenPCDet's live (vfe, backbones_3d) name -> class dicts."""
    register()
    from pcdet.models import backbones_3d
    from pcdet.models.backbones_3d import vfe
    return vfe.__all__, backbones_3d.__all__


# ----------------------------------------------------------------------------------------------------------
# The detector


def _detector_class():
    from easydict import EasyDict
    from pcdet.models import backbones_3d
    from pcdet.models.backbones_2d import map_to_bev
    from pcdet.models.backbones_3d import vfe
    from pcdet.models.detectors.detector3d_template import Detector3DTemplate

    from ..models import DECODERS
    from ..models.bevmae import BEVMAE
    from ..schema import validate_config

    class _OpenPCDetBEVMAE(BEVMAE):
        """BEVMAE whose VFE, encoder and map-to-BEV come from OpenPCDet's registries (so its `vfe.*` /
        `backbone_3d.*` weights are OpenPCDet's by construction), with OpenPCDet's checkpoint methods."""

        registry = {"vfe": vfe.__all__, "backbone_3d": backbones_3d.__all__,
                    "map_to_bev_module": map_to_bev.__all__, "bevmae_decoder": DECODERS}
        _load_state_dict = Detector3DTemplate._load_state_dict
        load_params_from_file = Detector3DTemplate.load_params_from_file
        load_params_with_optimizer = Detector3DTemplate.load_params_with_optimizer

        def __init__(self, model_cfg, num_class, dataset):
            data_cfg = getattr(dataset, "dataset_cfg", None)
            if data_cfg is not None:  # the cross-checks our own tools/train.py runs
                validate_config(EasyDict(DATA_CONFIG=data_cfg, MODEL=model_cfg))
            super().__init__(model_cfg=model_cfg, num_class=num_class, dataset=dataset)

        @property
        def mode(self):
            return "TRAIN" if self.training else "TEST"

    _OpenPCDetBEVMAE.__name__ = _OpenPCDetBEVMAE.__qualname__ = "OpenPCDetBEVMAE"
    _OpenPCDetBEVMAE.__module__ = __name__
    return _OpenPCDetBEVMAE


# ----------------------------------------------------------------------------------------------------------
# Datasets: label-free pre-training and collate, for BEV-MAE data configs only


def is_bevmae_data_config(dataset_cfg):
    """A BEV-MAE data config lists a masking step (bev_mae_masking, or voxel_mae_masking of the VoxelMAE
    baseline) in its DATA_PROCESSOR."""
    steps = dataset_cfg.get("DATA_PROCESSOR", None) if isinstance(dataset_cfg, dict) else None
    return any(isinstance(step, dict) and step.get("NAME") in MASKING_STEPS.values() for step in steps or [])


def label_free_data_config(dataset_cfg, logger=None):
    """A copy of a BEV-MAE data config with the label-only parts switched off (logged)."""
    logger = logger or _LOG
    cfg = copy.deepcopy(dataset_cfg)
    aug = cfg.get("DATA_AUGMENTOR", None)
    if aug is not None and not isinstance(aug, list):
        names = [a.get("NAME") for a in aug.get("AUG_CONFIG_LIST", []) or []]
        disabled = list(aug.get("DISABLE_AUG_LIST", []) or [])
        if "gt_sampling" in names and "gt_sampling" not in disabled:
            logger.info("BEV-MAE pre-training is label-free: gt_sampling disabled")
            disabled.append("gt_sampling")
        aug["DISABLE_AUG_LIST"] = disabled
    if cfg.get("BALANCED_RESAMPLING", False):
        logger.info("BEV-MAE pre-training is label-free: BALANCED_RESAMPLING (CBGS) disabled")
        cfg["BALANCED_RESAMPLING"] = False
    return cfg


def _install(cls, name, wrapper):
    current = cls.__dict__[name]
    is_static = isinstance(current, staticmethod)
    raw = current.__func__ if is_static else current
    original = getattr(raw, _MARK, raw)  # unwrap an earlier install (module reloaded)
    _ORIGINALS[name] = original
    setattr(wrapper, _MARK, original)
    setattr(cls, name, staticmethod(wrapper) if is_static else wrapper)


def _dataset_init(self, dataset_cfg=None, class_names=None, training=True, root_path=None, logger=None):
    label_free = dataset_cfg is not None and is_bevmae_data_config(dataset_cfg)
    if label_free:
        dataset_cfg = label_free_data_config(dataset_cfg, logger)
        validate_data_config(dataset_cfg)
    _ORIGINALS["__init__"](self, dataset_cfg=dataset_cfg, class_names=class_names, training=training,
                           root_path=root_path, logger=logger)
    if label_free:
        from . import sample_identity

        self._bevmae_label_free = True
        sample_identity.attach(self, dataset_cfg)


def _prepare_data(self, data_dict):
    if self.__dict__.get("_bevmae_label_free", False):
        return label_free_prepare_data(self, data_dict)
    return _ORIGINALS["prepare_data"](self, data_dict)


def label_free_prepare_data(dataset, data_dict):
    """DatasetTemplate.prepare_data for scans with or without boxes: augment, encode, process. Boxes, if the
    infos have them, follow the augmentation; a scan without boxes is used as it is (never re-sampled)."""
    if data_dict.get("gt_boxes", None) is None or "gt_names" not in data_dict:
        data_dict["gt_boxes"] = np.zeros((0, 7), dtype=np.float32)
        data_dict["gt_names"] = np.zeros(0, dtype=str)
    class_names = list(dataset.class_names)
    if dataset.training:
        keep = np.array([name in class_names for name in data_dict["gt_names"]], dtype=bool)
        calib = data_dict.get("calib", None)
        data_dict = dataset.data_augmentor.forward(data_dict={**data_dict, "gt_boxes_mask": keep})
        if calib is not None:
            data_dict["calib"] = calib
    if hasattr(dataset, "set_lidar_aug_matrix"):
        data_dict = dataset.set_lidar_aug_matrix(data_dict)

    names = data_dict["gt_names"]
    selected = np.array([name in class_names for name in names], dtype=bool)
    labels = np.array([class_names.index(name) + 1 for name in names[selected]], dtype=np.float32)
    data_dict["gt_boxes"] = np.concatenate([data_dict["gt_boxes"][selected], labels.reshape(-1, 1)], axis=1)
    data_dict["gt_names"] = names[selected]
    if data_dict.get("gt_boxes2d", None) is not None:
        data_dict["gt_boxes2d"] = data_dict["gt_boxes2d"][selected]

    if data_dict.get("points", None) is not None:
        data_dict = dataset.point_feature_encoder.forward(data_dict)
    from ..processor.sample_rng import RNG_KEY
    from . import sample_identity

    key = sample_identity.current_key(dataset)
    if key is not None:  # the masking steps draw from the sample's own stream
        data_dict[RNG_KEY] = key
    data_dict = dataset.data_processor.forward(data_dict=data_dict)
    data_dict.pop(RNG_KEY, None)
    data_dict.pop("gt_names", None)
    return data_dict


def _collate_batch(batch_list, _unused=False):
    """OpenPCDet's collate for every stock key; the bev_mae_masking outputs with the project's collate rules."""
    from ..datasets.dataset import collate_batch as bevmae_collate
    from ..processor.bev_masking import MASK_OUTPUT_KEYS
    from ..processor.voxel_masking import VOXEL_MASK_OUTPUT_KEYS

    ours, rest = [], []
    for sample in batch_list:
        mine = {key: sample[key] for key in MASK_OUTPUT_KEYS + VOXEL_MASK_OUTPUT_KEYS if key in sample}
        ours.append(mine)
        rest.append({k: v for k, v in sample.items() if k not in mine} if mine else sample)
    ret = _ORIGINALS["collate_batch"](rest, _unused)
    if any(ours):
        wanted = MASK_OUTPUT_KEYS if any(k in ours[0] for k in MASK_OUTPUT_KEYS) else VOXEL_MASK_OUTPUT_KEYS
        incomplete = [i for i, mine in enumerate(ours) if set(mine) != set(wanted)]
        if incomplete:
            raise ValueError(f"collate: samples {incomplete} of the batch lack some of {list(wanted)}; "
                             "every sample must go through the same masking step")
        extra = bevmae_collate(ours)
        extra.pop("batch_size", None)
        ret.update(extra)
    return ret


# ----------------------------------------------------------------------------------------------------------
# Fine-tuning: pre-trained weights through the reporting loader


def use_reporting_loader(pretrained_path, strict=True):
    """In this process, route `load_params_from_file(<pretrained_path>)` of every OpenPCDet detector through
    `transfer.load_pretrained` (per-module report; policy strict: loud failure on the encoder, else report).
    Loads of other files (resume, evaluation) stay OpenPCDet's. Returns a function that undoes it."""
    from pcdet.models.detectors.detector3d_template import Detector3DTemplate

    from ..transfer import load_pretrained

    register()
    current = Detector3DTemplate.__dict__["load_params_from_file"]
    original = getattr(current, _MARK, current)
    wanted = os.path.realpath(pretrained_path)

    def load_params_from_file(self, filename, logger, to_cpu=False, pre_trained_path=None):
        if pre_trained_path is None and os.path.realpath(filename) == wanted:
            return load_pretrained(self, filename, policy="strict" if strict else "report", logger=logger)
        return original(self, filename, logger, to_cpu=to_cpu, pre_trained_path=pre_trained_path)

    setattr(load_params_from_file, _MARK, original)
    Detector3DTemplate.load_params_from_file = load_params_from_file

    def restore():
        Detector3DTemplate.load_params_from_file = original
    return restore


# ----------------------------------------------------------------------------------------------------------
# check_transfer with OpenPCDet's encoder classes


def encoder_classes(builder="auto"):
    """(vfe classes, backbone_3d classes, source name): OpenPCDet's when it is usable (builder auto/openpcdet),
    else the project's (builder auto/project)."""
    from ..transfer import TransferError, project_registries

    if builder not in ("auto", "openpcdet", "project"):
        raise ValueError(f"builder {builder!r}: auto, openpcdet or project")
    if builder != "project":
        if available():
            vfe, backbones = encoder_registries()
            return vfe, backbones, "OpenPCDet"
        if builder == "openpcdet":
            raise TransferError(f"OpenPCDet is not usable here: {unavailable_reason()}")
    return project_registries()


def check_transfer(ckpt, cfg_file, base_dir=None, builder="auto", out=print, max_lines=30):
    """`transfer.check_transfer` with the encoder classes `encoder_classes(builder)` picks."""
    from ..transfer import check_transfer as check

    return check(ckpt, cfg_file, base_dir=base_dir, builder=encoder_classes(builder), out=out, max_lines=max_lines)
