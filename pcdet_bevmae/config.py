"""YAML configs with OpenPCDet's semantics.

- `_BASE_CONFIG_` is merged first, at any nesting level; dicts merge recursively, every other value
  (lists included) replaces the base value wholesale.
- `_BASE_CONFIG_` paths are tried relative to the including file's folder and each folder above it, then the
  working directory. So `cfgs/dataset_configs/x.yaml` in `cfgs/waymo/y.yaml` finds the repo's own file from
  the repo root and from `tools/` alike (and OpenPCDet's stock configs find theirs under OpenPCDet/tools),
  while OpenPCDet's own `cfg_from_yaml_file`, started from the repo root, loads the same files.
- `--set A.B.C VALUE ...` overrides existing keys with literal values (and sets the optional keys listed in
  defaults.OPTIONAL_KEYS, e.g. DATA_CONFIG.COLUMNS, which configs need not write).
- `project_root`: the one rule for the folder that relative paths of a config resolve from.

Tools load a config through `schema.load_config` (load, `--set`, validate).
"""
import ast
from collections import OrderedDict
from pathlib import Path

import yaml
from easydict import EasyDict

from .defaults import OPTIONAL_KEYS

CHECKOUT_ROOT = Path(__file__).resolve().parents[1]


class ConfigError(ValueError):
    """A config value is wrong; the message names the key, the value and the fix."""


def cfgs_folder(cfg_file):
    """The innermost `cfgs` folder holding `cfg_file` (resolved), or None outside any `cfgs/` tree."""
    parents = Path(cfg_file).resolve().parent.parts
    if "cfgs" not in parents:
        return None
    return Path(*parents[:len(parents) - parents[::-1].index("cfgs")])


def project_root(cfg_file=None):
    """The folder relative paths of a config resolve from (DATA_PATH, OpenPCDet's `_BASE_CONFIG_`): the folder
    holding `cfg_file`'s `cfgs/` tree (OpenPCDet/tools for stock configs, the checkout for ours); for a config
    outside any `cfgs/` tree, the working directory; with no config, this checkout (whose `cfgs/` holds the
    package's own configs)."""
    if cfg_file is None:
        return CHECKOUT_ROOT
    folder = cfgs_folder(cfg_file)
    return folder.parent if folder is not None else Path.cwd()


def _resolve_base(base, including_file, base_dir=None):
    base = Path(base)
    last = Path(base_dir) if base_dir is not None else Path.cwd()
    if base.is_absolute():
        candidates = [base]
    else:
        here = Path(including_file).resolve().parent if including_file else last
        candidates = [here / base] + [parent / base for parent in here.parents] + [last / base]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise ConfigError(
        f"_BASE_CONFIG_ '{base}' (in {including_file}) not found; tried: "
        + f"{candidates[0]}, the folders above it, {candidates[-1]}. Give the path relative to the including "
        "file or the repo root."
    )


def _load_yaml(path):
    try:
        with open(path, "r") as f:
            content = yaml.safe_load(f)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise ConfigError(f"{path}: not valid YAML{where}: {problem}; fix the file there") from err
    if content is None:
        return {}
    if not isinstance(content, dict):
        raise ConfigError(f"{path}: a config must be a mapping at the top level (KEY: value lines), got "
                          f"{type(content).__name__}; write it as one")
    return content


def merge_new_config(config, new_config, source_file=None, base_dir=None):
    """`new_config` merged into `config`; `base_dir`: the folder tried last for a relative `_BASE_CONFIG_`
    (default: the working directory, where OpenPCDet looks)."""
    if "_BASE_CONFIG_" in new_config:
        base_path = _resolve_base(new_config["_BASE_CONFIG_"], source_file, base_dir)
        base = EasyDict()
        merge_new_config(base, _load_yaml(base_path), source_file=base_path, base_dir=base_dir)
        config.update(base)

    for key, val in new_config.items():
        if not isinstance(val, dict):
            config[key] = val
            continue
        if key not in config or not isinstance(config[key], dict):
            config[key] = EasyDict()
        merge_new_config(config[key], val, source_file=source_file, base_dir=base_dir)
    return config


def cfg_from_yaml_file(cfg_file, config=None, base_dir=None):
    config = EasyDict() if config is None else config
    cfg_file = Path(cfg_file)
    if not cfg_file.is_file():
        raise ConfigError(f"config file {cfg_file} does not exist")
    merge_new_config(config, _load_yaml(cfg_file), source_file=cfg_file, base_dir=base_dir)
    return config


def _parse_literal(text):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def cfg_from_list(cfg_list, config):
    """Apply `--set` pairs: dotted keys that must exist, values parsed as Python literals."""
    if len(cfg_list) % 2 != 0:
        raise ConfigError(f"--set takes KEY VALUE pairs, got an odd number of items: {cfg_list}")
    for key, raw in zip(cfg_list[0::2], cfg_list[1::2]):
        parts = key.split(".")
        node = config
        for part in parts[:-1]:
            if part not in node or not isinstance(node[part], dict):
                raise ConfigError(f"--set {key}: '{part}' is not a section of the config")
            node = node[part]
        leaf = parts[-1]
        if leaf not in node:
            if key not in OPTIONAL_KEYS:
                raise ConfigError(f"--set {key}: no such key (--set only overrides keys the config already has, "
                                  f"and {sorted(OPTIONAL_KEYS)})")
            node[leaf] = OPTIONAL_KEYS[key]
        node[leaf] = _coerce(key, _parse_literal(raw), node[leaf])
    return config


def _coerce(key, value, current):
    if current is None or type(value) is type(current):
        return value
    if isinstance(current, dict):
        if not isinstance(value, str):
            raise ConfigError(f"--set {key}: expected 'k:v,k:v' for a section, got {value!r}")
        out = EasyDict(current)
        for item in value.split(","):
            k, _, v = item.partition(":")
            out[k] = _parse_literal(v)
        return out
    if isinstance(current, list):
        items = value if isinstance(value, (list, tuple)) else str(value).split(",")
        cast = type(current[0]) if current else (lambda x: x)
        return [cast(_parse_literal(v) if isinstance(v, str) else v) for v in items]
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if "auto" in (value, current) and isinstance(value, (bool, str)) and isinstance(current, (bool, str)):
        return value      # a True / False / auto switch (e.g. MODEL.DECODER.SPARSE)
    raise ConfigError(
        f"--set {key}: value {value!r} is a {type(value).__name__}, the config holds a {type(current).__name__} "
        f"({current!r})"
    )


def log_config_to_file(cfg, pre="cfg", logger=None):
    for key, val in cfg.items():
        if isinstance(val, dict):
            logger.info(f"----------- {key} -----------")
            log_config_to_file(val, pre=f"{pre}.{key}", logger=logger)
            continue
        logger.info(f"{pre}.{key}: {val}")


def to_plain(obj, leaf=None, keep_tuples=False, where="value"):
    """The one conversion to plain containers: EasyDicts become dicts (an OrderedDict stays one, with the
    `_metadata` a state_dict carries), tuples lists (kept as tuples when `keep_tuples`). Every other value is
    `leaf(value, where)` when `leaf` is given, else itself; `where` names the value for the leaf's errors."""
    if isinstance(obj, dict):
        out = OrderedDict() if isinstance(obj, OrderedDict) else {}
        for key, value in obj.items():
            out[to_plain(key, leaf, keep_tuples, where)] = to_plain(value, leaf, keep_tuples, f"{where}[{key!r}]")
        if hasattr(obj, "_metadata"):
            out._metadata = to_plain(obj._metadata, leaf, keep_tuples, f"{where}._metadata")
        return out
    if isinstance(obj, (list, tuple)):
        items = [to_plain(v, leaf, keep_tuples, f"{where}[{i}]") for i, v in enumerate(obj)]
        return tuple(items) if keep_tuples and isinstance(obj, tuple) else items
    return obj if leaf is None else leaf(obj, where)
