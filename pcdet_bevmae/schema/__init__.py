"""Checks run when a config loads: every key of defaults.py against its allowed values, defaults filled in, and
the cross-checks between the data and model sections. `load_config` is the one entry point of the tools.

Modules take their settings from `resolve(part, section)`: the part checked and completed by the same checks, so
a module built from a config part that was never validated (a test, the OpenPCDet bridge) sees the same values
and the same errors, and no module merges defaults itself.
"""
import copy

from easydict import EasyDict

from ..config import ConfigError, cfg_from_list, cfg_from_yaml_file
from ..defaults import (DATA_DEFAULTS, DETECTOR_DEFAULTS, ENCODER_STRIDES, FOLDER_DEFAULTS, KITTI_DEFAULTS,
                        MAP_TO_BEV_DEFAULTS, MASKING_STEPS, NUSCENES_DEFAULTS, SOURCE_DEFAULTS)
from .data import (apply_columns, check_data_keys, check_detector_keys, check_encoding, check_kitti_keys,
                   check_source_keys, parse_columns, parse_names, validate_data_config)
from .model import (_PREFIX, check_amp, check_bev_decoder, check_bev_picture, check_encoder, check_loss,
                    check_masking_step, check_vfe, check_voxel_decoder, check_voxel_masking_step)

__all__ = ["apply_columns", "load_config", "load_config_or_exit", "parse_columns", "parse_names", "resolve",
           "validate_config", "validate_data_config"]

# Parts resolved whole: the check completes (in place) a copy of the section.
_SECTION_PARTS = {"bev_mae_masking": check_masking_step, "voxel_mae_masking": check_voxel_masking_step,
                  "vfe": check_vfe, "decoder": check_bev_decoder, "voxel_decoder": check_voxel_decoder,
                  "loss": check_loss, "point_feature_encoding": check_encoding}
# Parts that are a few keys of a larger section: (their defaults, the check of their values or None).
_KEY_PARTS = {"dataset": (DATA_DEFAULTS, check_data_keys), "nuscenes": (NUSCENES_DEFAULTS, None),
              "kitti": (KITTI_DEFAULTS, check_kitti_keys), "folder": (FOLDER_DEFAULTS, None),
              "source": (SOURCE_DEFAULTS, check_source_keys), "detector": (DETECTOR_DEFAULTS, check_detector_keys)}


def resolve(part, section=None, **context):
    """The settings of one config part as its module uses them, in a new EasyDict (`section`, validated or not,
    is left as it is): checked and completed with the defaults of defaults.py. Section parts (the masking
    steps, MODEL.VFE / DECODER / LOSS, POINT_FEATURE_ENCODING) come whole; key parts (a dataset's, a source's
    or a detector's keys of defaults.py) hold their keys only. `context`: `num_bev_features` for "decoder",
    `where` (the section's name in messages) for "point_feature_encoding" and the key parts. Raises ConfigError."""
    section = {} if section is None else section
    if part in _SECTION_PARTS:
        return _SECTION_PARTS[part](EasyDict(copy.deepcopy(dict(section))), **context)
    if part not in _KEY_PARTS:
        raise KeyError(f"no config part {part!r}; parts: {sorted(_SECTION_PARTS) + sorted(_KEY_PARTS)}")
    defaults, check = _KEY_PARTS[part]
    settings = EasyDict({key: copy.deepcopy(section.get(key, default)) for key, default in defaults.items()})
    return settings if check is None else check(settings, **context)


def validate_config(cfg):
    """A BEV-MAE (or VoxelMAE baseline) pre-training config checked and completed with the defaults of
    defaults.py, in place: the one validation, run when the config loads (`load_config`; the OpenPCDet bridge
    when it builds the network). Modules read the completed config and check nothing again."""
    model_cfg = cfg.MODEL
    check_amp(cfg)
    check_bev_picture(cfg)
    model_name = model_cfg.get("NAME", "BEVMAE")
    if model_name not in MASKING_STEPS:
        raise ConfigError(f"MODEL.NAME = {model_name!r}: pre-training builds {sorted(MASKING_STEPS)}")
    masking, voxelize = validate_data_config(cfg.DATA_CONFIG, model_name)
    return _validate_voxel_mae(cfg) if model_name == "VoxelMAE" else _validate_bev_mae(cfg, masking, voxelize)


def _validate_bev_mae(cfg, masking, voxelize):
    data_cfg, model_cfg = cfg.DATA_CONFIG, cfg.MODEL
    encoder = check_encoder(model_cfg)
    if masking.BEV_STRIDE != ENCODER_STRIDES[encoder]:
        raise ConfigError(f"{_PREFIX}.BEV_STRIDE = {masking.BEV_STRIDE}: {encoder} has BEV stride "
                          f"{ENCODER_STRIDES[encoder]}; set BEV_STRIDE: {ENCODER_STRIDES[encoder]}")
    voxel_size = voxelize.VOXEL_SIZE
    expected_cell = [round(masking.BEV_STRIDE * v, 6) for v in voxel_size[:2]]
    if "CELL_SIZE" in masking:
        got = [round(float(c), 6) for c in masking.CELL_SIZE]
        if got != expected_cell:
            raise ConfigError(f"{_PREFIX}.CELL_SIZE = {list(masking.CELL_SIZE)}: a cell is BEV_STRIDE x VOXEL_SIZE = "
                              f"{masking.BEV_STRIDE} x {list(voxel_size[:2])} = {expected_cell}; set CELL_SIZE: "
                              f"{expected_cell} or remove it")

    vfe = check_vfe(model_cfg.VFE)
    used = list(data_cfg.POINT_FEATURE_ENCODING.used_feature_list)
    if "TOKEN_DIM" in vfe and vfe.TOKEN_DIM != len(used):
        raise ConfigError(f"MODEL.VFE.TOKEN_DIM = {vfe.TOKEN_DIM}: the token replaces voxel features, so its width "
                          f"must equal the {len(used)} point features {used}; set TOKEN_DIM: {len(used)} or remove it")
    bev = {**MAP_TO_BEV_DEFAULTS, **model_cfg.get("MAP_TO_BEV", {})}
    check_bev_decoder(model_cfg.setdefault("DECODER", {}), int(bev["NUM_BEV_FEATURES"]))
    loss = check_loss(model_cfg.setdefault("LOSS", {}))
    if loss.W_COORD == 0 and loss.W_DENSITY == 0:
        raise ConfigError("MODEL.LOSS: W_COORD and W_DENSITY are both 0; nothing would be learned")
    return cfg


def _validate_voxel_mae(cfg):
    model_cfg = cfg.MODEL
    check_encoder(model_cfg)
    vfe = check_vfe(model_cfg.VFE)
    if vfe.NAME == "PointTokenVFE" and vfe.POINT_TOKEN:
        raise ConfigError("MODEL.VFE: VoxelMAE removes masked voxels from the input, so a point token would never be "
                          "used; set VFE.NAME: MeanVFE (or POINT_TOKEN: False)")
    check_voxel_decoder(model_cfg.setdefault("DECODER", {}))
    loss = check_loss(model_cfg.setdefault("LOSS", {}))
    if loss.W_COORD <= 0:
        raise ConfigError(f"MODEL.LOSS.W_COORD = {loss.W_COORD}: VoxelMAE learns from the Chamfer term only; "
                          "set it > 0")
    if loss.W_DENSITY != 0:
        raise ConfigError(f"MODEL.LOSS.W_DENSITY = {loss.W_DENSITY}: VoxelMAE has no density target; set W_DENSITY: 0")
    return cfg


def load_config(cfg_file, set_cfgs=None, validate=True):
    """The config of `cfg_file` with `--set` pairs applied and, with `validate`, checked and completed by
    validate_config (a BEV-MAE / VoxelMAE pre-training config). Raises ConfigError."""
    cfg = cfg_from_yaml_file(cfg_file)
    if set_cfgs:
        cfg_from_list(list(set_cfgs), cfg)
    if validate:
        validate_config(cfg)
    return cfg


def load_config_or_exit(cfg_file, set_cfgs=None, validate=True):
    """load_config for command-line tools: a ConfigError ends the program with a message naming the file."""
    try:
        return load_config(cfg_file, set_cfgs, validate)
    except ConfigError as err:
        raise SystemExit(f"config error in {cfg_file}: {err}")
