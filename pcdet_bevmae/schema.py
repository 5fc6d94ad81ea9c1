"""Checks run when a config loads: every key of defaults.py against its allowed values, defaults filled in, and
the cross-checks between the data and model sections. `load_config` is the one entry point of the tools."""
from .config import ConfigError, cfg_from_list, cfg_from_yaml_file
from .defaults import (AMP_DEFAULTS, AMP_DTYPE_NAMES, COLUMNS_DATASETS, COORD_TARGETS, DECODER_DEFAULTS,
                       DECODER_KEYS, DECODER_TYPES, DENSITY_TARGETS, ENCODER_STRIDES, FOLDER_DEFAULTS, LOSS_DEFAULTS,
                       MAP_TO_BEV_DEFAULTS, MASKING_DEFAULTS, MASKING_KEYS, MASKING_STEPS, PICTURE_DEFAULTS,
                       TRANSFORMER_DEFAULTS, VFE_DEFAULTS, VFE_KEYS, VFE_NAMES, VOXEL_DECODER_DEFAULTS,
                       VOXEL_MASKING_DEFAULTS, VOXEL_MASKING_KEYS)

_PREFIX = "DATA_CONFIG.DATA_PROCESSOR[bev_mae_masking]"
_VOXEL_PREFIX = "DATA_CONFIG.DATA_PROCESSOR[voxel_mae_masking]"


def _unknown(section, keys, allowed):
    extra = sorted(set(keys) - set(allowed))
    if extra:
        raise ConfigError(f"{section}: unknown key(s) {extra}; allowed: {sorted(allowed)} (see pcdet_bevmae/defaults.py)")


def _check_ratio(prefix, ratio):
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0 < ratio < 1:
        raise ConfigError(f"{prefix}.MASK_RATIO = {ratio!r}: must be a number in (0, 1), e.g. 0.7")


def _positive_int(key, value, hint):
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{key} = {value!r}: a positive integer ({hint})")


def _validate_voxel_masking_step(config):
    _unknown(_VOXEL_PREFIX, config.keys(), VOXEL_MASKING_KEYS)
    for key, default in VOXEL_MASKING_DEFAULTS.items():
        config.setdefault(key, default)
    _check_ratio(_VOXEL_PREFIX, config.MASK_RATIO)
    if config.COORD_TARGET not in COORD_TARGETS:
        raise ConfigError(f"{_VOXEL_PREFIX}.COORD_TARGET = {config.COORD_TARGET!r}: use one of {list(COORD_TARGETS)}")


def _validate_masking_step(config):
    _unknown(_PREFIX, config.keys(), MASKING_KEYS)
    for key, default in MASKING_DEFAULTS.items():
        config.setdefault(key, default)
    _check_ratio(_PREFIX, config.MASK_RATIO)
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


def _check_masking_steps(steps, model_name):
    names = [s.get("NAME") for s in steps]
    wanted = MASKING_STEPS[model_name]
    others = [name for name in MASKING_STEPS.values() if name != wanted and name in names]
    if others:
        raise ConfigError(f"DATA_CONFIG.DATA_PROCESSOR: MODEL.NAME {model_name} masks with '{wanted}'; remove "
                          f"the {others} step (restate DATA_PROCESSOR in full: lists replace the base's wholesale)")
    masking = _find_step(steps, wanted)
    if masking is None:
        raise ConfigError(f"DATA_CONFIG.DATA_PROCESSOR has no '{wanted}' step: add one after "
                          "transform_points_to_voxels (see cfgs/waymo/bevmae_pretrain.yaml, "
                          "cfgs/waymo/ablations/masking_voxel.yaml)")
    voxelize = _find_step(steps, "transform_points_to_voxels")
    if voxelize is None or names.index("transform_points_to_voxels") > names.index(wanted):
        raise ConfigError(f"DATA_CONFIG.DATA_PROCESSOR: '{wanted}' must come after 'transform_points_to_voxels'")
    return masking, voxelize


def _check_encoder(model_cfg):
    encoder = model_cfg.BACKBONE_3D.NAME
    if encoder not in ENCODER_STRIDES:
        raise ConfigError(f"MODEL.BACKBONE_3D.NAME = {encoder!r}: BEV-MAE supports {sorted(ENCODER_STRIDES)}")
    return encoder


def _check_loss(model_cfg):
    """MODEL.LOSS checked, its defaults filled in (in place); returns it."""
    loss = model_cfg.setdefault("LOSS", {})
    _unknown("MODEL.LOSS", loss.keys(), set(LOSS_DEFAULTS))
    for key, default in LOSS_DEFAULTS.items():
        loss.setdefault(key, default)
        if isinstance(loss[key], bool) or not isinstance(loss[key], (int, float)) or loss[key] < 0:
            raise ConfigError(f"MODEL.LOSS.{key} = {loss[key]!r}: a non-negative number")
    return loss


def _check_vfe(vfe):
    """MODEL.VFE checked, PointTokenVFE's defaults filled in (in place); returns it."""
    _unknown("MODEL.VFE", vfe.keys(), VFE_KEYS)
    if vfe.NAME not in VFE_NAMES:
        raise ConfigError(f"MODEL.VFE.NAME = {vfe.NAME!r}: use one of {list(VFE_NAMES)}")
    if vfe.NAME == "PointTokenVFE":
        for key, default in VFE_DEFAULTS.items():
            vfe.setdefault(key, default)
        if not isinstance(vfe.POINT_TOKEN, bool):
            raise ConfigError(f"MODEL.VFE.POINT_TOKEN = {vfe.POINT_TOKEN!r}: True or False")
    return vfe


def _check_voxel_decoder(decoder):
    """MODEL.DECODER of VoxelMAE checked, its defaults filled in (in place); returns it."""
    # SPARSE belongs to the BEV decoder; configs inheriting the BEV-MAE model section carry it (auto or off).
    if decoder.get("SPARSE", False) is True:
        raise ConfigError("MODEL.DECODER.SPARSE: only the BEV conv3x3 decoder has a sparse form; set it False for "
                          "VoxelMAE")
    decoder.pop("SPARSE", None)
    _unknown("MODEL.DECODER", decoder.keys(), set(VOXEL_DECODER_DEFAULTS))
    for key, default in VOXEL_DECODER_DEFAULTS.items():
        decoder.setdefault(key, default)
    if decoder.NAME != "VoxelMAEDecoder" or decoder.TYPE != "sparse_inverse":
        raise ConfigError(f"MODEL.DECODER = {decoder.NAME}/{decoder.TYPE}: VoxelMAE uses NAME: VoxelMAEDecoder, "
                          "TYPE: sparse_inverse")
    _positive_int("MODEL.DECODER.NUM_PRED_POINTS", decoder.NUM_PRED_POINTS, "5 per masked voxel")
    return decoder


def _check_bev_decoder(decoder, num_bev_features):
    """MODEL.DECODER of BEVMAE checked, its defaults filled in (in place); returns it."""
    _unknown("MODEL.DECODER", decoder.keys(), DECODER_KEYS)
    for key, default in DECODER_DEFAULTS.items():
        decoder.setdefault(key, default)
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
        for key, default in TRANSFORMER_DEFAULTS.items():
            decoder.setdefault(key, default)
    if "WINDOW_SIZE" in decoder:
        _positive_int("MODEL.DECODER.WINDOW_SIZE", decoder.WINDOW_SIZE, "cells per window side, e.g. 8")
    if "NUM_HEADS" in decoder:
        _positive_int("MODEL.DECODER.NUM_HEADS", decoder.NUM_HEADS, "e.g. 8")
        if num_bev_features % decoder.NUM_HEADS:
            raise ConfigError(f"MODEL.DECODER.NUM_HEADS = {decoder.NUM_HEADS}: must divide the "
                              f"{num_bev_features} BEV channels (MAP_TO_BEV.NUM_BEV_FEATURES), e.g. 8")
    if "MLP_RATIO" in decoder:
        ratio = decoder.MLP_RATIO
        if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or ratio <= 0:
            raise ConfigError(f"MODEL.DECODER.MLP_RATIO = {ratio!r}: a positive number (4.0)")
    return decoder


def parse_columns(value, where="DATA_CONFIG.COLUMNS"):
    """COLUMNS as a list of names: from a list, or from 'x,y,z,intensity' (brackets and quotes allowed)."""
    if isinstance(value, str):
        names = [n.strip().strip("'\"") for n in value.strip().strip("[]").split(",")]
        names = [n for n in names if n]
    elif isinstance(value, (list, tuple)) and all(isinstance(n, str) for n in value):
        names = [n.strip() for n in value]
    else:
        raise ConfigError(f"{where} = {value!r}: the names of the files' columns, e.g. x,y,z,intensity")
    if not names:
        raise ConfigError(f"{where} = {value!r}: name the files' columns, e.g. x,y,z,intensity")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"{where} = {names}: {twice} named twice; give each column its own name")
    lacking = [n for n in ("x", "y", "z") if n not in names]
    if lacking:
        raise ConfigError(f"{where} = {names}: no {lacking} column; the encoder needs x, y, z (name the columns "
                          "as they are in the files, e.g. x,y,z,intensity)")
    return names


def apply_columns(data_cfg, where="DATA_CONFIG"):
    """Resolve COLUMNS into POINT_FEATURE_ENCODING (in place; applying it twice changes nothing).

    Returns the used features the columns lack (dropped from used_feature_list)."""
    columns = data_cfg.get("COLUMNS", FOLDER_DEFAULTS["COLUMNS"])
    if columns is None:
        return []
    dataset = data_cfg.get("DATASET")
    if dataset == "CombinedDataset":
        raise ConfigError(f"{where}.COLUMNS: a CombinedDataset's sources read their own files; give COLUMNS to the "
                          f"folder source ({where}.SOURCES[i].COLUMNS) instead")
    if dataset not in COLUMNS_DATASETS:
        raise ConfigError(f"{where}.COLUMNS is for folders of scans (DATASET FolderDataset); {dataset} files have "
                          f"fixed columns: remove COLUMNS, or add --set {where}.DATASET FolderDataset")
    names = parse_columns(columns, f"{where}.COLUMNS")
    encoding = data_cfg.POINT_FEATURE_ENCODING
    used = list(encoding.get("used_feature_list", names))
    dropped = [f for f in used if f not in names]
    encoding.src_feature_list = names
    encoding.used_feature_list = [f for f in used if f in names]
    data_cfg.COLUMNS = names
    return dropped


def check_point_features(data_cfg, where="DATA_CONFIG"):
    """COLUMNS applied, then used_feature_list against src_feature_list, as ConfigErrors naming the fix."""
    apply_columns(data_cfg, where)
    encoding = data_cfg.get("POINT_FEATURE_ENCODING")
    if not encoding or "used_feature_list" not in encoding:
        raise ConfigError(f"{where}.POINT_FEATURE_ENCODING.used_feature_list is missing: list the point features "
                          "the encoder reads, e.g. ['x', 'y', 'z', 'intensity']")
    used = list(encoding.used_feature_list)
    if used[:3] != ["x", "y", "z"]:
        raise ConfigError(f"{where}.POINT_FEATURE_ENCODING.used_feature_list {used}: must start with x, y, z")
    if data_cfg.get("DATASET") == "CombinedDataset":
        return used  # each source names its own columns
    folder = data_cfg.get("DATASET") in COLUMNS_DATASETS
    fix = (f"name the files' columns with --set {where}.COLUMNS x,y,z,intensity (as many names as the files have "
           "columns; the config's features the files lack are dropped)") if folder else \
        "list the dataset's columns in src_feature_list"
    if "src_feature_list" not in encoding:
        raise ConfigError(f"{where}.POINT_FEATURE_ENCODING.src_feature_list is missing: {fix}")
    src = list(encoding.src_feature_list)
    missing = [f for f in used if f not in src]
    if missing:
        raise ConfigError(f"{where}.POINT_FEATURE_ENCODING: used features {missing} are not among the columns "
                          f"{src}; {fix}")
    return used


def _check_amp(cfg):
    optim_cfg = cfg.setdefault("OPTIMIZATION", {})
    for key, default in AMP_DEFAULTS.items():
        optim_cfg.setdefault(key, default)
    if not isinstance(optim_cfg.USE_AMP, bool):
        raise ConfigError(f"OPTIMIZATION.USE_AMP = {optim_cfg.USE_AMP!r}: True or False")
    if optim_cfg.AMP_DTYPE not in AMP_DTYPE_NAMES:
        raise ConfigError(f"OPTIMIZATION.AMP_DTYPE = {optim_cfg.AMP_DTYPE!r}: use one of {list(AMP_DTYPE_NAMES)}")
    scale = optim_cfg.LOSS_SCALE_FP16
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or scale <= 0:
        raise ConfigError(f"OPTIMIZATION.LOSS_SCALE_FP16 = {scale!r}: a positive number (65536.0)")


def _check_bev_picture(cfg):
    optim_cfg = cfg.setdefault("OPTIMIZATION", {})
    for key, default in PICTURE_DEFAULTS.items():
        optim_cfg.setdefault(key, default)
    interval = optim_cfg["BEV_PICTURE_INTERVAL"]
    if isinstance(interval, bool) or not isinstance(interval, int) or interval < 0:
        raise ConfigError(f"OPTIMIZATION.BEV_PICTURE_INTERVAL = {interval!r}: iterations between two BEV pictures "
                          "in TensorBoard, a whole number >= 0 (200; 0 switches them off)")


def _listed_model(steps):
    """The pre-training model whose masking step a DATA_PROCESSOR lists (BEVMAE when it lists none or both, so
    the masking-step check names the fix)."""
    names = {s.get("NAME") for s in steps}
    listed = [model for model, step in MASKING_STEPS.items() if step in names]
    return listed[0] if len(listed) == 1 else "BEVMAE"


def validate_data_config(data_cfg, model_name=None):
    """DATA_CONFIG of a pre-training config checked and its masking step's defaults filled in (in place): the
    point features, and the masking step of `model_name` (None: the one DATA_PROCESSOR lists) after the
    voxelization. Returns (masking step, voxelization step). The OpenPCDet bridge runs it when a dataset is
    built from a BEV-MAE data config."""
    check_point_features(data_cfg)
    steps = data_cfg.get("DATA_PROCESSOR", [])
    model_name = model_name or _listed_model(steps)
    masking, voxelize = _check_masking_steps(steps, model_name)
    (_validate_voxel_masking_step if model_name == "VoxelMAE" else _validate_masking_step)(masking)
    return masking, voxelize


def validate_config(cfg):
    """A BEV-MAE (or VoxelMAE baseline) pre-training config checked and completed with the defaults of
    defaults.py, in place: the one validation, run when the config loads (`load_config`; the OpenPCDet bridge
    when it builds the network). Modules read the completed config and check nothing again."""
    model_cfg = cfg.MODEL
    _check_amp(cfg)
    _check_bev_picture(cfg)
    model_name = model_cfg.get("NAME", "BEVMAE")
    if model_name not in MASKING_STEPS:
        raise ConfigError(f"MODEL.NAME = {model_name!r}: pre-training builds {sorted(MASKING_STEPS)}")
    masking, voxelize = validate_data_config(cfg.DATA_CONFIG, model_name)
    return _validate_voxel_mae(cfg) if model_name == "VoxelMAE" else _validate_bev_mae(cfg, masking, voxelize)


def _validate_bev_mae(cfg, masking, voxelize):
    data_cfg, model_cfg = cfg.DATA_CONFIG, cfg.MODEL
    encoder = _check_encoder(model_cfg)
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

    vfe = _check_vfe(model_cfg.VFE)
    used = list(data_cfg.POINT_FEATURE_ENCODING.used_feature_list)
    if "TOKEN_DIM" in vfe and vfe.TOKEN_DIM != len(used):
        raise ConfigError(f"MODEL.VFE.TOKEN_DIM = {vfe.TOKEN_DIM}: the token replaces voxel features, so its width "
                          f"must equal the {len(used)} point features {used}; set TOKEN_DIM: {len(used)} or remove it")
    bev = {**MAP_TO_BEV_DEFAULTS, **model_cfg.get("MAP_TO_BEV", {})}
    _check_bev_decoder(model_cfg.setdefault("DECODER", {}), int(bev["NUM_BEV_FEATURES"]))
    loss = _check_loss(model_cfg)
    if loss.W_COORD == 0 and loss.W_DENSITY == 0:
        raise ConfigError("MODEL.LOSS: W_COORD and W_DENSITY are both 0; nothing would be learned")
    return cfg


def _validate_voxel_mae(cfg):
    model_cfg = cfg.MODEL
    _check_encoder(model_cfg)
    vfe = _check_vfe(model_cfg.VFE)
    if vfe.NAME == "PointTokenVFE" and vfe.POINT_TOKEN:
        raise ConfigError("MODEL.VFE: VoxelMAE removes masked voxels from the input, so a point token would never be "
                          "used; set VFE.NAME: MeanVFE (or POINT_TOKEN: False)")
    _check_voxel_decoder(model_cfg.setdefault("DECODER", {}))
    loss = _check_loss(model_cfg)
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
