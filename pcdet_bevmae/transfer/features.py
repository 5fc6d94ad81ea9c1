"""Detector configs as OpenPCDet reads them, and the names of a checkpoint's input features."""
import ast
import os
from pathlib import Path

from ..config import ConfigError, cfg_from_yaml_file, project_root
from ..schema import apply_columns
from .encoder import TransferError

LOGGED_FEATURES = "cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list: "


def load_detector_config(cfg_file, base_dir=None):
    """A detector config as OpenPCDet reads it: `_BASE_CONFIG_` paths relative to its tools/ folder.

    The base folder is `base_dir`, else `config.project_root(cfg_file)`: the folder that holds the config's
    `cfgs/` tree (OpenPCDet/tools for stock configs, the project root for ours), else the working directory.
    """
    cfg_file = Path(cfg_file).resolve()
    base = Path(base_dir) if base_dir is not None else project_root(cfg_file)
    cwd = os.getcwd()
    try:
        os.chdir(base)
        return cfg_from_yaml_file(cfg_file)
    except ConfigError as err:
        raise TransferError(f"{err} (base folder for _BASE_CONFIG_: {base}; pass --base_dir "
                            "OpenPCDet/tools for a stock OpenPCDet config kept elsewhere)") from None
    finally:
        os.chdir(cwd)


def parse_feature_list(text):
    return [f.strip() for f in str(text).split(",") if f.strip()]


def _features_from_cfg(cfg_file):
    """used_feature_list of a pre-training config; `_BASE_CONFIG_: cfgs/...` also resolves from the project root,
    so the copy tools/train.py leaves in a run folder reads from anywhere."""
    try:
        cfg = cfg_from_yaml_file(cfg_file)
    except ConfigError:
        cfg = load_detector_config(cfg_file, base_dir=project_root())
    apply_columns(cfg.DATA_CONFIG)
    return list(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)


def features_from_run_log(run_dir):
    """(used_feature_list, log file) as the newest train_*.log of a run folder records it (after `--set` and
    DATA_CONFIG.COLUMNS), or (None, None)."""
    for log_file in sorted(Path(run_dir).glob("train_*.log"), reverse=True):
        try:
            lines = log_file.read_text(errors="replace").splitlines()
        except OSError:
            continue
        for line in reversed(lines):
            if LOGGED_FEATURES in line:
                try:
                    value = ast.literal_eval(line.split(LOGGED_FEATURES, 1)[1].strip())
                except (ValueError, SyntaxError):
                    break
                if isinstance(value, list) and all(isinstance(v, str) for v in value):
                    return value, log_file
                break
    return None, None


def find_pretrain_features(ckpt, state, pretrain_cfg=None, feature_list=None):
    """(feature list of the checkpoint's first layer, where it came from).

    In order: `feature_list` given, `pretrain_cfg` given, a `used_feature_list` stored in the checkpoint, the
    config the run's log records (<run>/ckpt/<ckpt>.pth -> <run>/train_*.log: with `--set` and COLUMNS applied),
    the config copy that tools/train.py leaves in the run folder (<run>/*.yaml).
    """
    if feature_list:
        return list(feature_list), "--feature_list"
    if pretrain_cfg:
        return _features_from_cfg(pretrain_cfg), f"--pretrain_cfg {pretrain_cfg}"
    stored = state.get("used_feature_list")
    if isinstance(stored, (list, tuple)) and stored:
        return list(stored), "the checkpoint"
    run_dir = Path(ckpt).resolve().parent.parent
    logged, log_file = features_from_run_log(run_dir)
    if logged:
        return logged, f"the run's log {log_file}"
    candidates = sorted(run_dir.glob("*.yaml"))
    if len(candidates) == 1:
        try:
            return _features_from_cfg(candidates[0]), f"the run's config copy {candidates[0]}"
        except (ConfigError, TransferError, KeyError, AttributeError) as err:
            raise TransferError(f"could not read the feature list from {candidates[0]} ({err}); pass "
                                "--pretrain_cfg CFG or --feature_list x,y,z,...") from None
    return None, None
