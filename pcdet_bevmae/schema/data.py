"""The data-side parts of the schema: the point features and COLUMNS, the masking steps' place in
DATA_PROCESSOR, and the dataset keys with defaults in defaults.py."""
from ..config import ConfigError
from ..defaults import COLUMNS_DATASETS, DATA_DEFAULTS, FOLDER_DEFAULTS, MASKING_STEPS
from .common import _check_bool, _is_number
from .model import check_masking_step, check_voxel_masking_step

ENCODING_TYPES = ("absolute_coordinates_encoding",)
FOLDER_FIX = ("for a folder of scans name the files' columns with DATA_CONFIG.COLUMNS (e.g. x,y,z,intensity), which "
              "drops the used features they lack")


def parse_names(value):
    """Names from 'x,y,z,intensity' (brackets and quotes allowed) or from a list of strings; None for any other
    value. Empty names are left out."""
    if isinstance(value, str):
        names = [n.strip().strip("'\"") for n in value.strip().strip("[]").split(",")]
        return [n for n in names if n]
    if isinstance(value, (list, tuple)) and all(isinstance(n, str) for n in value):
        return [n.strip() for n in value]
    return None


def parse_columns(value, where="DATA_CONFIG.COLUMNS"):
    """COLUMNS as a list of names: from a list, or from 'x,y,z,intensity' (brackets and quotes allowed)."""
    names = parse_names(value)
    if names is None:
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


def _encoding_key(where):
    return f"{where}.POINT_FEATURE_ENCODING" if where else "POINT_FEATURE_ENCODING"


def _check_used_starts_with_xyz(used, where):
    if used[:3] != ["x", "y", "z"]:
        raise ConfigError(f"{_encoding_key(where)}.used_feature_list {used}: must start with x, y, z")


def _check_used_among_columns(used, src, where, fix):
    missing = [f for f in used if f not in src]
    if missing:
        raise ConfigError(f"{_encoding_key(where)}: used features {missing} are not among the columns {src}; {fix}")


def check_encoding(encoding, where=None):
    """A POINT_FEATURE_ENCODING as the point-feature encoder reads it (`where`: the section above it, None when
    unknown); returns it."""
    key = _encoding_key(where)
    if encoding.get("encoding_type") not in ENCODING_TYPES:
        raise ConfigError(f"{key}.encoding_type {encoding.get('encoding_type')!r}: only "
                          "absolute_coordinates_encoding is supported")
    for name in ("used_feature_list", "src_feature_list"):
        if name not in encoding:
            raise ConfigError(f"{key}.{name} is missing: list the point features, e.g. ['x', 'y', 'z', 'intensity']")
    _check_used_starts_with_xyz(list(encoding.used_feature_list), where)
    _check_used_among_columns(list(encoding.used_feature_list), list(encoding.src_feature_list), where, FOLDER_FIX)
    return encoding


def check_point_features(data_cfg, where="DATA_CONFIG"):
    """COLUMNS applied, then used_feature_list against src_feature_list, as ConfigErrors naming the fix."""
    apply_columns(data_cfg, where)
    encoding = data_cfg.get("POINT_FEATURE_ENCODING")
    if not encoding or "used_feature_list" not in encoding:
        raise ConfigError(f"{where}.POINT_FEATURE_ENCODING.used_feature_list is missing: list the point features "
                          "the encoder reads, e.g. ['x', 'y', 'z', 'intensity']")
    used = list(encoding.used_feature_list)
    _check_used_starts_with_xyz(used, where)
    if data_cfg.get("DATASET") == "CombinedDataset":
        return used  # each source names its own columns
    folder = data_cfg.get("DATASET") in COLUMNS_DATASETS
    fix = (f"name the files' columns with --set {where}.COLUMNS x,y,z,intensity (as many names as the files have "
           "columns; the config's features the files lack are dropped)") if folder else \
        "list the dataset's columns in src_feature_list"
    if "src_feature_list" not in encoding:
        raise ConfigError(f"{where}.POINT_FEATURE_ENCODING.src_feature_list is missing: {fix}")
    _check_used_among_columns(used, list(encoding.src_feature_list), where, fix)
    return used


def check_data_keys(settings, where="DATA_CONFIG"):
    """SEED, MAX_BAD_SAMPLE_FRACTION and DROP_REPEATED_SWEEPS, those `settings` gives; returns it."""
    seed = settings.get("SEED", DATA_DEFAULTS["SEED"])
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"{where}.SEED = {seed!r}: a whole number >= 0, the base seed of the per-sample random "
                          f"streams ({DATA_DEFAULTS['SEED']})")
    fraction = settings.get("MAX_BAD_SAMPLE_FRACTION", DATA_DEFAULTS["MAX_BAD_SAMPLE_FRACTION"])
    if not _is_number(fraction) or not 0 <= fraction <= 1:
        raise ConfigError(f"{where}.MAX_BAD_SAMPLE_FRACTION = {fraction!r}: a number in [0, 1], the share of bad "
                          f"(replaced) samples training tolerates ({DATA_DEFAULTS['MAX_BAD_SAMPLE_FRACTION']})")
    if "DROP_REPEATED_SWEEPS" in settings:
        _check_bool(f"{where}.DROP_REPEATED_SWEEPS", settings["DROP_REPEATED_SWEEPS"])
    return settings


def check_kitti_keys(settings, where="DATA_CONFIG"):
    shape = settings.IMAGE_SHAPE
    if not isinstance(shape, (list, tuple)) or len(shape) != 2:
        raise ConfigError(f"{where}.IMAGE_SHAPE = {shape}: [height, width], e.g. [375, 1242]")
    return settings


def check_source_keys(settings, where="DATA_CONFIG.SOURCES[i]"):
    weight = settings.WEIGHT
    if not _is_number(weight) or weight < 0:
        raise ConfigError(f"{where}.WEIGHT = {weight!r}: a non-negative number")
    return settings


def check_detector_keys(settings, where="MODEL"):
    _check_bool(f"{where}.PRETRAINED_STRICT", settings.PRETRAINED_STRICT)
    return settings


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


def _listed_model(steps):
    """The pre-training model whose masking step a DATA_PROCESSOR lists (BEVMAE when it lists none or both, so
    the masking-step check names the fix)."""
    names = {s.get("NAME") for s in steps}
    listed = [model for model, step in MASKING_STEPS.items() if step in names]
    return listed[0] if len(listed) == 1 else "BEVMAE"


def validate_data_config(data_cfg, model_name=None):
    """DATA_CONFIG of a pre-training config checked and its masking step's defaults filled in (in place): the
    point features, the keys of DATA_DEFAULTS (checked where given, not filled in), and the masking step of
    `model_name` (None: the one DATA_PROCESSOR lists) after the voxelization. Returns (masking step, voxelization
    step). The OpenPCDet bridge runs it when a dataset is built from a BEV-MAE data config."""
    check_point_features(data_cfg)
    check_data_keys(data_cfg)
    steps = data_cfg.get("DATA_PROCESSOR", [])
    model_name = model_name or _listed_model(steps)
    masking, voxelize = _check_masking_steps(steps, model_name)
    (check_voxel_masking_step if model_name == "VoxelMAE" else check_masking_step)(masking)
    return masking, voxelize
