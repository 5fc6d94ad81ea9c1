"""Every config key BEV-MAE adds, with its default and meaning, and the checks run when a config loads.

Masking step (an entry of DATA_CONFIG.DATA_PROCESSOR, after transform_points_to_voxels):
    NAME: bev_mae_masking
    MASK_RATIO: 0.7               fraction of each sample's non-empty BEV cells that is masked, in (0, 1)
    BEV_STRIDE: 8                 fine voxels per BEV cell side; must equal the encoder's BEV stride (8)
    CELL_SIZE: [0.8, 0.8]         optional; if given it must equal BEV_STRIDE * VOXEL_SIZE[:2]
    COORD_TARGET: normalized      normalized (offsets / cell size) | absolute (metres)
    DENSITY_TARGET: occupied_volume   occupied_volume | official | num_points

MODEL (NAME: BEVMAE):
    VFE.NAME: PointTokenVFE       MeanVFE features; masked voxels get the learnable token
    VFE.POINT_TOKEN: True         False drops masked voxels from the encoder input instead
    VFE.TOKEN_DIM                 optional; if given it must equal the number of point features
    BACKBONE_3D.NAME              VoxelResBackBone8x | VoxelBackBone8x (stock, untouched); USE_BIAS as OpenPCDet
    MAP_TO_BEV.NAME: HeightCompression, NUM_BEV_FEATURES: 256
    DECODER.TYPE: conv3x3         one 3x3 conv + BN + ReLU on the BEV map
    DECODER.NUM_PRED_POINTS: 20   points predicted per masked cell
    LOSS.W_COORD: 1.0, LOSS.W_DENSITY: 1.0   weights of the Chamfer and density terms (0 switches one off)
"""
from .config import ConfigError

ENCODER_STRIDES = {"VoxelBackBone8x": 8, "VoxelResBackBone8x": 8}
VFE_NAMES = ("MeanVFE", "PointTokenVFE")
DECODER_TYPES = ("conv3x3",)

MASKING_DEFAULTS = {"MASK_RATIO": 0.7, "BEV_STRIDE": 8, "COORD_TARGET": "normalized",
                    "DENSITY_TARGET": "occupied_volume"}
MASKING_KEYS = set(MASKING_DEFAULTS) | {"NAME", "CELL_SIZE"}
VFE_KEYS = {"NAME", "POINT_TOKEN", "TOKEN_DIM"}
DECODER_DEFAULTS = {"NAME": "BEVMAEDecoder", "TYPE": "conv3x3", "NUM_PRED_POINTS": 20}
LOSS_DEFAULTS = {"W_COORD": 1.0, "W_DENSITY": 1.0}

_PREFIX = "DATA_CONFIG.DATA_PROCESSOR[bev_mae_masking]"


def _unknown(section, keys, allowed):
    extra = sorted(set(keys) - set(allowed))
    if extra:
        raise ConfigError(f"{section}: unknown key(s) {extra}; allowed: {sorted(allowed)} (see pcdet_bevmae/schema.py)")


def validate_masking_step(config):
    from .processor.bev_masking import COORD_TARGETS, DENSITY_TARGETS

    _unknown(_PREFIX, config.keys(), MASKING_KEYS)
    for key, default in MASKING_DEFAULTS.items():
        config.setdefault(key, default)
    ratio = config.MASK_RATIO
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0 < ratio < 1:
        raise ConfigError(f"{_PREFIX}.MASK_RATIO = {ratio!r}: must be a number in (0, 1), e.g. 0.7")
    stride = config.BEV_STRIDE
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise ConfigError(f"{_PREFIX}.BEV_STRIDE = {stride!r}: must be a positive integer (8 for the stock encoders)")
    if config.COORD_TARGET not in COORD_TARGETS:
        raise ConfigError(f"{_PREFIX}.COORD_TARGET = {config.COORD_TARGET!r}: use one of {list(COORD_TARGETS)}")
    if config.DENSITY_TARGET not in DENSITY_TARGETS:
        raise ConfigError(f"{_PREFIX}.DENSITY_TARGET = {config.DENSITY_TARGET!r}: use one of {list(DENSITY_TARGETS)}")


def _find_step(processor_list, name):
    for step in processor_list:
        if step.get("NAME") == name:
            return step
    return None


def validate_config(cfg):
    """Cross-checks between the data and model sections of a BEV-MAE pre-training config."""
    data_cfg, model_cfg = cfg.DATA_CONFIG, cfg.MODEL
    steps = data_cfg.get("DATA_PROCESSOR", [])
    names = [s.get("NAME") for s in steps]
    masking = _find_step(steps, "bev_mae_masking")
    voxelize = _find_step(steps, "transform_points_to_voxels")
    if masking is None:
        raise ConfigError("DATA_CONFIG.DATA_PROCESSOR has no 'bev_mae_masking' step: add one after "
                          "transform_points_to_voxels (see cfgs/waymo/bevmae_pretrain.yaml)")
    if voxelize is None or names.index("transform_points_to_voxels") > names.index("bev_mae_masking"):
        raise ConfigError("DATA_CONFIG.DATA_PROCESSOR: 'bev_mae_masking' must come after 'transform_points_to_voxels'")
    validate_masking_step(masking)

    encoder = model_cfg.BACKBONE_3D.NAME
    if encoder not in ENCODER_STRIDES:
        raise ConfigError(f"MODEL.BACKBONE_3D.NAME = {encoder!r}: BEV-MAE supports {sorted(ENCODER_STRIDES)}")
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

    vfe = model_cfg.VFE
    _unknown("MODEL.VFE", vfe.keys(), VFE_KEYS)
    if vfe.NAME not in VFE_NAMES:
        raise ConfigError(f"MODEL.VFE.NAME = {vfe.NAME!r}: use one of {list(VFE_NAMES)}")
    num_features = len(data_cfg.POINT_FEATURE_ENCODING.used_feature_list)
    if "TOKEN_DIM" in vfe and vfe.TOKEN_DIM != num_features:
        raise ConfigError(f"MODEL.VFE.TOKEN_DIM = {vfe.TOKEN_DIM}: the token replaces voxel features, so its width "
                          f"must equal the {num_features} point features "
                          f"{list(data_cfg.POINT_FEATURE_ENCODING.used_feature_list)}; set TOKEN_DIM: {num_features} "
                          "or remove it")

    decoder = model_cfg.setdefault("DECODER", {})
    _unknown("MODEL.DECODER", decoder.keys(), set(DECODER_DEFAULTS))
    for key, default in DECODER_DEFAULTS.items():
        decoder.setdefault(key, default)
    if decoder.TYPE not in DECODER_TYPES:
        raise ConfigError(f"MODEL.DECODER.TYPE = {decoder.TYPE!r}: use one of {list(DECODER_TYPES)}")
    if isinstance(decoder.NUM_PRED_POINTS, bool) or not isinstance(decoder.NUM_PRED_POINTS, int) \
            or decoder.NUM_PRED_POINTS < 1:
        raise ConfigError(f"MODEL.DECODER.NUM_PRED_POINTS = {decoder.NUM_PRED_POINTS!r}: a positive integer (20)")

    loss = model_cfg.setdefault("LOSS", {})
    _unknown("MODEL.LOSS", loss.keys(), set(LOSS_DEFAULTS))
    for key, default in LOSS_DEFAULTS.items():
        loss.setdefault(key, default)
        if isinstance(loss[key], bool) or not isinstance(loss[key], (int, float)) or loss[key] < 0:
            raise ConfigError(f"MODEL.LOSS.{key} = {loss[key]!r}: a non-negative number")
    if loss.W_COORD == 0 and loss.W_DENSITY == 0:
        raise ConfigError("MODEL.LOSS: W_COORD and W_DENSITY are both 0; nothing would be learned")
    return cfg
