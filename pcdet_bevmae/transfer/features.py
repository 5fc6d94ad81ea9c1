"""Detector configs as OpenPCDet reads them, and the names of a checkpoint's input features."""
from pathlib import Path

from ..config import ConfigError, cfg_from_yaml_file, project_root
from ..checkpoints.provenance import config_features
from ..schema import apply_columns
from .encoder import TransferError, describe_encoder


def load_detector_config(cfg_file, base_dir=None):
    """A detector config as OpenPCDet reads it: `_BASE_CONFIG_` paths relative to its tools/ folder.

    The base folder is `base_dir`, else `config.project_root(cfg_file)`: the folder that holds the config's
    `cfgs/` tree (OpenPCDet/tools for stock configs, the project root for ours), else the working directory.
    """
    cfg_file = Path(cfg_file).resolve()
    base = Path(base_dir) if base_dir is not None else project_root(cfg_file)
    try:
        return cfg_from_yaml_file(cfg_file, base_dir=base)
    except ConfigError as err:
        raise TransferError(f"{err} (base folder for _BASE_CONFIG_: {base}; pass --base_dir "
                            "OpenPCDet/tools for a stock OpenPCDet config kept elsewhere)") from None


def _features_from_cfg(cfg_file):
    """used_feature_list of a pre-training config; `_BASE_CONFIG_: cfgs/...` also resolves from the project root,
    so the copy tools/train.py leaves in a run folder reads from anywhere."""
    try:
        cfg = cfg_from_yaml_file(cfg_file)
    except ConfigError:
        cfg = load_detector_config(cfg_file, base_dir=project_root())
    apply_columns(cfg.DATA_CONFIG)
    return list(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)


# Checkpoints that store no feature list (written by pcdet_bevmae before 0.1.0 stored one, by OpenPCDet, or the
# official BEV-MAE release): the features OpenPCDet's configs feed for a first layer of that width.
GUESSED_FEATURES = {
    3: ["x", "y", "z"],
    4: ["x", "y", "z", "intensity"],
    5: ["x", "y", "z", "intensity", "elongation"],  # Waymo; nuScenes feeds x, y, z, intensity, timestamp
}
GUESS_NOTE = "a guess from the first layer's width"


def stored_features(state):
    """The feature list a checkpoint stores (`used_feature_list`, else its config's), or None."""
    stored = state.get("used_feature_list")
    if isinstance(stored, (list, tuple)) and stored and all(isinstance(f, str) for f in stored):
        return list(stored)
    config = state.get("config")
    return config_features(config) if isinstance(config, dict) else None


def guess_features(state):
    """(feature list, note) for a checkpoint that stores none, from the width of its first layer; (None, None)
    when the width names no stock feature set."""
    model_state = state.get("model_state")
    info = describe_encoder(model_state) if isinstance(model_state, dict) else None
    width = info["in_channels"] if info else None
    guess = GUESSED_FEATURES.get(width)
    if guess is None:
        return None, None
    note = (f"{GUESS_NOTE} ({width} input channels; the checkpoint stores no feature list): if it was pre-trained "
            f"on other features, e.g. nuScenes' x,y,z,intensity,timestamp, pass --feature_list")
    return list(guess), note


def find_pretrain_features(ckpt, state, pretrain_cfg=None, feature_list=None, guess=True):
    """(feature list of the checkpoint's first layer, where it came from), or (None, None).

    In order: `feature_list` given, `pretrain_cfg` given, the list the checkpoint stores (`used_feature_list`,
    else its `config`), and, with `guess`, the stock feature set of the first layer's width (the origin then says
    it is a guess). `ckpt` names the file in messages.
    """
    if feature_list:
        return list(feature_list), "--feature_list"
    if pretrain_cfg:
        return _features_from_cfg(pretrain_cfg), f"--pretrain_cfg {pretrain_cfg}"
    stored = stored_features(state)
    if stored:
        return stored, "the checkpoint"
    if guess:
        return guess_features(state)
    return None, None
