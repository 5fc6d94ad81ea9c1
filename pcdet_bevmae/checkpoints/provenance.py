"""What made a checkpoint, stored in it: the resolved config, the input features, the encoder, the package version.

Every value is a plain Python value (dict, list, str, int, float, bool, None), so `torch.load(...,
weights_only=True)` reads the file, and nothing needs the config files or the run folder later.

    config              the resolved config (after `_BASE_CONFIG_`, `--set` and DATA_CONFIG.COLUMNS), a plain dict
    used_feature_list   the names of the first layer's input channels' source features (OpenPCDet's
                        POINT_FEATURE_ENCODING.used_feature_list)
    encoder_class       the class of `backbone_3d` (VoxelResBackBone8x, VoxelBackBone8x)
    package_version     the pcdet_bevmae version that wrote the file
"""
import numpy as np

from ..config import to_plain
from ..version import __version__

PROVENANCE_KEYS = ("config", "used_feature_list", "encoder_class", "package_version")


def _config_leaf(value, where):
    if isinstance(value, np.ndarray):
        return to_plain(value.tolist(), _config_leaf, where=where)
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)  # a Path, or anything else a config may hold


def plain_config(value):
    """`value` (an EasyDict config) as plain dicts, lists, strings and numbers; anything else as its str()."""
    return to_plain(value, _config_leaf, where="config")


def config_features(config):
    """used_feature_list of a (plain or EasyDict) config, or None."""
    try:
        features = config["DATA_CONFIG"]["POINT_FEATURE_ENCODING"]["used_feature_list"]
    except (KeyError, TypeError):
        return None
    if isinstance(features, (list, tuple)) and features and all(isinstance(f, str) for f in features):
        return list(features)
    return None


def encoder_class_of(model=None, config=None):
    """The class name of the model's `backbone_3d`, else MODEL.BACKBONE_3D.NAME of the config, else None."""
    backbone = getattr(model, "backbone_3d", None) if model is not None else None
    if backbone is not None:
        return type(backbone).__name__
    try:
        return str(config["MODEL"]["BACKBONE_3D"]["NAME"])
    except (KeyError, TypeError):
        return None


def provenance_entries(config, used_feature_list, encoder_class):
    """The PROVENANCE_KEYS entries, this package's version included."""
    return {"config": config, "used_feature_list": used_feature_list, "encoder_class": encoder_class,
            "package_version": __version__}


def provenance(cfg=None, model=None):
    """The entries PROVENANCE_KEYS of a checkpoint written for `model` trained with `cfg` (either may be None)."""
    config = plain_config(cfg) if cfg is not None else None
    return provenance_entries(config, config_features(config) if config is not None else None,
                              encoder_class_of(model, config))
