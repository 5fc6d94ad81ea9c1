"""The model-side parts of the schema: the masking steps, MODEL.VFE / DECODER / LOSS and the OPTIMIZATION keys
the pre-training adds. Each check fills its part's defaults (defaults.py) in place and returns the part."""
from ..config import ConfigError
from ..defaults import (AMP_DEFAULTS, AMP_DTYPE_NAMES, COORD_TARGETS, DECODER_DEFAULTS, DECODER_KEYS,
                        DECODER_TYPES, DENSITY_TARGETS, ENCODER_STRIDES, LOSS_DEFAULTS, MASKING_DEFAULTS,
                        MASKING_KEYS, PICTURE_DEFAULTS, TRANSFORMER_DEFAULTS, VFE_DEFAULTS, VFE_KEYS, VFE_NAMES,
                        VOXEL_DECODER_DEFAULTS, VOXEL_MASKING_DEFAULTS, VOXEL_MASKING_KEYS)
from .common import _check_bool, _check_ratio, _fill, _is_number, _positive_int, _unknown

_PREFIX = "DATA_CONFIG.DATA_PROCESSOR[bev_mae_masking]"
_VOXEL_PREFIX = "DATA_CONFIG.DATA_PROCESSOR[voxel_mae_masking]"


def check_voxel_masking_step(config):
    """The voxel_mae_masking step checked, its defaults filled in (in place); returns it."""
    _unknown(_VOXEL_PREFIX, config.keys(), VOXEL_MASKING_KEYS)
    _fill(config, VOXEL_MASKING_DEFAULTS)
    _check_ratio(_VOXEL_PREFIX, config.MASK_RATIO)
    if config.COORD_TARGET not in COORD_TARGETS:
        raise ConfigError(f"{_VOXEL_PREFIX}.COORD_TARGET = {config.COORD_TARGET!r}: use one of {list(COORD_TARGETS)}")
    return config


def check_masking_step(config):
    """The bev_mae_masking step checked, its defaults filled in (in place); returns it."""
    _unknown(_PREFIX, config.keys(), MASKING_KEYS)
    _fill(config, MASKING_DEFAULTS)
    _check_ratio(_PREFIX, config.MASK_RATIO)
    stride = config.BEV_STRIDE
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ConfigError(f"{_PREFIX}.BEV_STRIDE = {stride!r}: must be a positive integer (8 for the stock encoders)")
    if config.COORD_TARGET not in COORD_TARGETS:
        raise ConfigError(f"{_PREFIX}.COORD_TARGET = {config.COORD_TARGET!r}: use one of {list(COORD_TARGETS)}")
    if config.DENSITY_TARGET not in DENSITY_TARGETS:
        raise ConfigError(f"{_PREFIX}.DENSITY_TARGET = {config.DENSITY_TARGET!r}: use one of {list(DENSITY_TARGETS)}")
    return config


def check_encoder(model_cfg):
    encoder = model_cfg.BACKBONE_3D.NAME
    if encoder not in ENCODER_STRIDES:
        raise ConfigError(f"MODEL.BACKBONE_3D.NAME = {encoder!r}: BEV-MAE supports {sorted(ENCODER_STRIDES)}")
    return encoder


def check_loss(loss):
    """MODEL.LOSS checked, its defaults filled in (in place); returns it."""
    _unknown("MODEL.LOSS", loss.keys(), set(LOSS_DEFAULTS))
    for key, default in LOSS_DEFAULTS.items():
        loss.setdefault(key, default)
        if not _is_number(loss[key]) or loss[key] < 0:
            raise ConfigError(f"MODEL.LOSS.{key} = {loss[key]!r}: a non-negative number")
    return loss


def check_vfe(vfe):
    """MODEL.VFE checked, PointTokenVFE's defaults filled in (in place); returns it."""
    _unknown("MODEL.VFE", vfe.keys(), VFE_KEYS)
    if vfe.get("NAME") not in VFE_NAMES:
        raise ConfigError(f"MODEL.VFE.NAME = {vfe.get('NAME')!r}: use one of {list(VFE_NAMES)}")
    if vfe.NAME == "PointTokenVFE":
        _fill(vfe, VFE_DEFAULTS)
        _check_bool("MODEL.VFE.POINT_TOKEN", vfe.POINT_TOKEN)
    return vfe


def check_voxel_decoder(decoder):
    """MODEL.DECODER of VoxelMAE checked, its defaults filled in (in place); returns it."""
    # SPARSE belongs to the BEV decoder; configs inheriting the BEV-MAE model section carry it (auto or off).
    if decoder.get("SPARSE", False) is True:
        raise ConfigError("MODEL.DECODER.SPARSE: only the BEV conv3x3 decoder has a sparse form; set it False for "
                          "VoxelMAE")
    decoder.pop("SPARSE", None)
    _unknown("MODEL.DECODER", decoder.keys(), set(VOXEL_DECODER_DEFAULTS))
    _fill(decoder, VOXEL_DECODER_DEFAULTS)
    if decoder.NAME != "VoxelMAEDecoder" or decoder.TYPE != "sparse_inverse":
        raise ConfigError(f"MODEL.DECODER = {decoder.NAME}/{decoder.TYPE}: VoxelMAE uses NAME: VoxelMAEDecoder, "
                          "TYPE: sparse_inverse")
    _positive_int("MODEL.DECODER.NUM_PRED_POINTS", decoder.NUM_PRED_POINTS, "5 per masked voxel")
    return decoder


def _check_transformer_keys(decoder, num_bev_features):
    if "WINDOW_SIZE" in decoder:
        _positive_int("MODEL.DECODER.WINDOW_SIZE", decoder.WINDOW_SIZE, "cells per window side, e.g. 8")
    if "NUM_HEADS" in decoder:
        _positive_int("MODEL.DECODER.NUM_HEADS", decoder.NUM_HEADS, "e.g. 8")
        if num_bev_features % decoder.NUM_HEADS:
            raise ConfigError(f"MODEL.DECODER.NUM_HEADS = {decoder.NUM_HEADS}: must divide the "
                              f"{num_bev_features} BEV channels (MAP_TO_BEV.NUM_BEV_FEATURES), e.g. 8")
    if "MLP_RATIO" in decoder:
        ratio = decoder.MLP_RATIO
        if not _is_number(ratio) or ratio <= 0:
            raise ConfigError(f"MODEL.DECODER.MLP_RATIO = {ratio!r}: a positive number (4.0)")


def check_bev_decoder(decoder, num_bev_features):
    """MODEL.DECODER of BEVMAE checked against the map's `num_bev_features` channels, its defaults filled in
    (in place); returns it."""
    _unknown("MODEL.DECODER", decoder.keys(), DECODER_KEYS)
    _fill(decoder, DECODER_DEFAULTS)
    if decoder.NAME != "BEVMAEDecoder":
        raise ConfigError(f"MODEL.DECODER.NAME = {decoder.NAME!r}: BEVMAE uses BEVMAEDecoder (pick the block with "
                          "DECODER.TYPE)")
    if decoder.TYPE not in DECODER_TYPES:
        raise ConfigError(f"MODEL.DECODER.TYPE = {decoder.TYPE!r}: use one of {list(DECODER_TYPES)}")
    _positive_int("MODEL.DECODER.NUM_PRED_POINTS", decoder.NUM_PRED_POINTS, "20")
    if not (isinstance(decoder.SPARSE, bool) or decoder.SPARSE == "auto"):
        raise ConfigError(f"MODEL.DECODER.SPARSE = {decoder.SPARSE!r}: True, False or auto")
    if decoder.SPARSE is True and decoder.TYPE != "conv3x3":
        raise ConfigError(f"MODEL.DECODER.SPARSE: True applies to TYPE conv3x3 only (TYPE is {decoder.TYPE!r}); "
                          "set SPARSE: auto or False")
    if decoder.TYPE == "transformer":
        _fill(decoder, TRANSFORMER_DEFAULTS)
    _check_transformer_keys(decoder, num_bev_features)
    return decoder


def check_amp(cfg):
    optim_cfg = _fill(cfg.setdefault("OPTIMIZATION", {}), AMP_DEFAULTS)
    _check_bool("OPTIMIZATION.USE_AMP", optim_cfg.USE_AMP)
    if optim_cfg.AMP_DTYPE not in AMP_DTYPE_NAMES:
        raise ConfigError(f"OPTIMIZATION.AMP_DTYPE = {optim_cfg.AMP_DTYPE!r}: use one of {list(AMP_DTYPE_NAMES)}")
    scale = optim_cfg.LOSS_SCALE_FP16
    if not _is_number(scale) or scale <= 0:
        raise ConfigError(f"OPTIMIZATION.LOSS_SCALE_FP16 = {scale!r}: a positive number (65536.0)")


def check_bev_picture(cfg):
    optim_cfg = _fill(cfg.setdefault("OPTIMIZATION", {}), PICTURE_DEFAULTS)
    interval = optim_cfg["BEV_PICTURE_INTERVAL"]
    if isinstance(interval, bool) or not isinstance(interval, int) or interval < 0:
        raise ConfigError(f"OPTIMIZATION.BEV_PICTURE_INTERVAL = {interval!r}: iterations between two BEV pictures "
                          "in TensorBoard, a whole number >= 0 (200; 0 switches them off)")
