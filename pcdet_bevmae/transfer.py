"""Pre-trained encoder weights → detectors.

- `plan_transfer`: for every weight of a model, whether a checkpoint would update it (same name and shape,
  or a spconv 1.x layout that converts), and why not otherwise.
- `load_encoder_weights`: the loader behind every load of pre-trained weights into a detector. It logs
  `loaded/total` per module and refuses, before changing anything, when an encoder weight (`vfe.*`,
  `backbone_3d.*`) would keep its initial value; `strict=False` (MODEL.PRETRAINED_STRICT: False) loads what
  matches instead.
- `check_transfer`: what a checkpoint gives the encoder of a detector config (tools/check_transfer.py).
- `export_backbone`: a backbone-only checkpoint, with the first layer's input channels adapted on request
  (tools/export_pretrained.py).

Nothing here imports OpenPCDet: the VFE / encoder classes come from the caller (OpenPCDet's registries through
compat/openpcdet.py when it is installed, else the project's own layer-for-layer copies).
"""
import ast
import logging
import os
import tempfile
from collections import Counter, OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .config import ConfigError, cfg_from_yaml_file
from .engine.checkpoint import load_checkpoint, load_pretrained, save_checkpoint
from .version import __version__

_LOG = logging.getLogger(__name__)

ENCODER_PREFIXES = ("vfe", "backbone_3d")
FIRST_LAYER_KEY = "backbone_3d.conv_input.0.weight"
XYZ = ("x", "y", "z")
GRID_STEPS = ("transform_points_to_voxels", "transform_points_to_voxels_placeholder", "calculate_grid_size")

SPCONV1_TO_NATIVE = "spconv 1.x [kD,kH,kW,in,out] -> [kD,kH,kW,out,in]"
SPCONV1_TO_KRSC = "spconv 1.x [kD,kH,kW,in,out] -> KRSC [out,kD,kH,kW,in]"


class TransferError(ValueError):
    """A checkpoint, config or request that cannot give what was asked; the message says what to change."""


class PretrainedLoadError(ValueError):
    """Encoder weights of a detector would not be updated by the pre-trained checkpoint."""


def _prefix(key):
    return key.split(".", 1)[0]


def _shape(value):
    return tuple(value.shape) if hasattr(value, "shape") else None


def spconv_weight_keys(model):
    """State-dict keys of the weights of every spconv convolution in `model`."""
    try:
        from spconv.pytorch.conv import SparseConvolution
    except ImportError:  # pragma: no cover - spconv is a dependency
        return set()
    return {(f"{name}.weight" if name else "weight") for name, module in model.named_modules()
            if isinstance(module, SparseConvolution)}


def convert_spconv1(value, expected_shape):
    """A spconv 1.x weight [kD,kH,kW,in,out] in the model's layout, as OpenPCDet's loader converts it.

    Returns (tensor, description), or None when neither conversion gives `expected_shape`.
    """
    if not isinstance(value, torch.Tensor) or value.dim() != 5:
        return None
    native = value.transpose(-1, -2)
    if tuple(native.shape) == tuple(expected_shape):
        return native.contiguous(), SPCONV1_TO_NATIVE
    krsc = value.permute(4, 0, 1, 2, 3)
    if tuple(krsc.shape) == tuple(expected_shape):
        return krsc.contiguous(), SPCONV1_TO_KRSC
    return None


@dataclass
class KeyPlan:
    key: str
    status: str  # load | convert | mismatch | missing
    expected: tuple
    found: tuple = None
    note: str = ""

    @property
    def updated(self):
        return self.status in ("load", "convert")


@dataclass
class TransferPlan:
    entries: list = field(default_factory=list)       # one KeyPlan per model key, in model order
    unexpected: list = field(default_factory=list)    # (key, shape) of checkpoint keys the model lacks
    converted: dict = field(default_factory=dict)     # key -> tensor in the model's layout

    def with_status(self, *statuses, prefixes=None):
        return [e for e in self.entries if e.status in statuses
                and (prefixes is None or _prefix(e.key) in prefixes)]

    def not_updated(self, prefixes=None):
        return self.with_status("mismatch", "missing", prefixes=prefixes)

    def per_prefix(self, prefixes=None):
        """prefix -> (updated, total), for the given prefixes or all of the model's, in model order."""
        order = list(prefixes) if prefixes is not None else list(dict.fromkeys(_prefix(e.key) for e in self.entries))
        counts = OrderedDict((p, [0, 0]) for p in order)
        for e in self.entries:
            p = _prefix(e.key)
            if p in counts:
                counts[p][1] += 1
                counts[p][0] += e.updated
        return OrderedDict((p, tuple(v)) for p, v in counts.items())


def plan_transfer(target_state, source_state, spconv_keys=()):
    """What loading `source_state` into a model with `target_state` would do, key by key."""
    plan = TransferPlan(unexpected=[(k, _shape(v)) for k, v in source_state.items() if k not in target_state])
    for key, value in target_state.items():
        expected = _shape(value)
        if key not in source_state:
            plan.entries.append(KeyPlan(key, "missing", expected))
            continue
        found = _shape(source_state[key])
        if found == expected:
            plan.entries.append(KeyPlan(key, "load", expected, found))
            continue
        converted = convert_spconv1(source_state[key], expected) if key in spconv_keys else None
        if converted is not None:
            plan.converted[key] = converted[0]
            plan.entries.append(KeyPlan(key, "convert", expected, found, converted[1]))
        else:
            plan.entries.append(KeyPlan(key, "mismatch", expected, found))
    return plan


def _kernel_layout(weight_shape, out_channels):
    """'krsc' ([out,k,k,k,in]), 'spconv1' ([k,k,k,in,out]) or None, for a first-layer weight of known width."""
    if weight_shape is None or len(weight_shape) != 5:
        return None
    if weight_shape[0] == out_channels and weight_shape[1:4] == (3, 3, 3):
        return "krsc"
    if weight_shape[:3] == (3, 3, 3) and weight_shape[4] == out_channels:
        return "spconv1"
    return None


def describe_encoder(state, prefix="backbone_3d."):
    """Which stock encoder layout a state dict holds, read from its key names and first layer."""
    keys = [k for k in state if k.startswith(prefix)]
    if not keys:
        return None
    if f"{prefix}conv1.0.conv1.weight" in state:
        name, bias = "VoxelResBackBone8x", f"{prefix}conv1.0.conv1.bias" in state
    elif f"{prefix}conv1.0.0.weight" in state:
        name, bias = "VoxelBackBone8x", False
    else:
        name, bias = "unknown layout", None
    first = _shape(state.get(f"{prefix}conv_input.0.weight"))
    layout = _kernel_layout(first, 16)
    in_channels = {"krsc": first[-1], "spconv1": first[3]}.get(layout) if first else None
    return {"name": name, "bias": bias, "in_channels": in_channels, "layout": layout, "num_keys": len(keys)}


def format_encoder(info):
    if info is None:
        return "no backbone_3d.* weights"
    parts = [info["name"]]
    if info["name"] == "VoxelResBackBone8x":
        parts.append("with block biases" if info["bias"] else "without block biases (USE_BIAS: False)")
    if info["in_channels"] is not None:
        parts.append(f"{info['in_channels']} input channels")
    parts.append({"krsc": "spconv 2.x KRSC weights", "spconv1": "spconv 1.x weights"}.get(info["layout"],
                                                                                          "unknown weight layout"))
    parts.append(f"{info['num_keys']} keys")
    return ", ".join(parts)


def first_layer_hint(ckpt_in, det_in, det_features=None, ckpt_features=None, ckpt="CKPT"):
    """Why the first layer does not load (its last dim is the number of point features) and the export that fits
    it to the detector."""
    det = input_channel_order(det_features) if det_features else None
    theirs = input_channel_order(ckpt_features) if ckpt_features else None
    if theirs is None or len(theirs) != ckpt_in or det is None:
        return (f"the checkpoint's first layer takes {ckpt_in} point features, the detector feeds "
                f"{det_in}{f' {det}' if det else ''}: pre-train with the detector's "
                "POINT_FEATURE_ENCODING, or adapt the first layer with tools/export_pretrained.py --keep_features "
                "<the detector's features> --feature_list <the checkpoint's features> (--zero_new_features for "
                "features it was not pre-trained on)")
    new = [f for f in det if f not in theirs]
    dropped = [f for f in theirs if f not in det]
    why = f"the checkpoint's first layer was pre-trained on {ckpt_in} point features {theirs}, the detector feeds " \
          f"{len(det)} {det}"
    parts = []
    if new:
        parts.append(f"{new} {'has' if len(new) == 1 else 'have'} no pre-trained weights")
    if dropped:
        parts.append(f"{dropped} {'is' if len(dropped) == 1 else 'are'} not fed by the detector")
    command = (f"python tools/export_pretrained.py --ckpt {ckpt} --out backbone_{len(det)}ch.pth --keep_features "
               f"{','.join(det)}" + (" --zero_new_features" if new else ""))
    effect = (f" ({', '.join(new)}: zero-initialised weights, so the layer computes what it learnt until "
              "fine-tuning trains them)") if new else ""
    return f"{why}: {'; '.join(parts)}. Fit the first layer to the detector with `{command}`{effect}, then " \
           f"fine-tune with --pretrained_model backbone_{len(det)}ch.pth"


def mismatch_hints(plan, target_state, source_state, det_features=None, ckpt_features=None, ckpt="CKPT"):
    """Sentences that say why encoder weights do not load and what to do about it."""
    hints = []
    model_enc, ckpt_enc = describe_encoder(target_state), describe_encoder(source_state)
    if ckpt_enc is None:
        return ["the checkpoint holds no backbone_3d.* weights: is it a BEV-MAE / OpenPCDet checkpoint?"]
    if model_enc is None:
        return hints
    if model_enc["name"] != ckpt_enc["name"]:
        hints.append(f"the checkpoint holds a {ckpt_enc['name']} encoder, the detector builds "
                     f"{model_enc['name']}: pre-train with the config for this detector (cfgs/waymo/"
                     "bevmae_pretrain_voxelnet.yaml for VoxelBackBone8x, cfgs/waymo/bevmae_pretrain.yaml or "
                     "cfgs/nuscenes/*.yaml for VoxelResBackBone8x)")
    elif model_enc["bias"] and ckpt_enc["bias"] is False:
        hints.append("the checkpoint's encoder has no block biases (pre-trained with USE_BIAS: False) but the "
                     "detector's has: pre-train without USE_BIAS: False, or set MODEL.BACKBONE_3D.USE_BIAS: False "
                     "in the detector config")
    first = next((e for e in plan.entries if e.key == FIRST_LAYER_KEY and e.status == "mismatch"), None)
    if first is not None and model_enc["in_channels"] != ckpt_enc["in_channels"]:
        hints.append(first_layer_hint(ckpt_enc["in_channels"], model_enc["in_channels"], det_features, ckpt_features,
                                      ckpt))
    return hints


def encoder_prefixes_of(state, prefixes=ENCODER_PREFIXES):
    """The encoder prefixes that hold weights in this state dict (a parameter-free MeanVFE has none)."""
    present = {_prefix(k) for k in state}
    return [p for p in prefixes if p in present]


@contextmanager
def _state_file(filename, state, plan):
    """The checkpoint path to load: the original, or a temporary copy with spconv 1.x weights converted."""
    if not plan.converted:
        yield filename
        return
    model_state = dict(state["model_state"])
    model_state.update(plan.converted)
    fd, tmp = tempfile.mkstemp(suffix=".pth", prefix="bevmae_converted_")
    os.close(fd)
    try:
        save_checkpoint({"model_state": model_state, "version": state.get("version")}, tmp)
        yield tmp
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_encoder_weights(model, filename, logger=None, strict=True, encoder_prefixes=ENCODER_PREFIXES):
    """Load pre-trained weights into a detector, reporting per module and failing loudly on the encoder.

    Weights load by exact name and shape (spconv 1.x weights are converted first, as OpenPCDet does). Logs
    `<module>: loaded/total` for every top-level module of the model, then `==> Done (loaded n/N)`. With
    strict=True, raises PretrainedLoadError before changing the model if any weight under `encoder_prefixes`
    would not be updated; the message names each one with its expected and found shape.
    """
    logger = logger or _LOG
    filename = os.fspath(filename)
    model = model.module if isinstance(model, (nn.parallel.DistributedDataParallel, nn.DataParallel)) else model
    state = load_checkpoint(filename)
    source = state["model_state"]
    target = model.state_dict()
    plan = plan_transfer(target, source, spconv_weight_keys(model))
    logger.info("==> Loading pre-trained weights from %s (version: %s)", filename, state.get("version"))
    encoder = encoder_prefixes_of(target, encoder_prefixes)
    for prefix, (done, total) in plan.per_prefix().items():
        if prefix not in encoder:
            logger.info("%s: %d/%d", prefix, done, total)
    for entry in plan.with_status("convert"):
        logger.info("Converted %s from %s to %s (%s)", entry.key, entry.found, entry.expected, entry.note)
    with _state_file(filename, state, plan) as path:
        try:
            report = load_pretrained(model, path, logger=logger, strict=strict, report_prefixes=encoder)
        except ValueError as err:
            text = str(err).replace(path, filename)
            hints = mismatch_hints(plan, target, source)
            lines = [f"pre-trained encoder weights do not fit this detector: {text}"]
            lines += [f"  hint: {h}" for h in hints]
            lines.append("  (set MODEL.PRETRAINED_STRICT: False to load the weights that match anyway)")
            raise PretrainedLoadError("\n".join(lines)) from None
    not_updated = plan.not_updated(encoder)
    if not_updated:
        logger.warning("PRETRAINED_STRICT is False: %d encoder weights keep their initial values", len(not_updated))
    return report


# ----------------------------------------------------------------------------------------------------------
# check_transfer: a detector config's encoder, built without data


def load_detector_config(cfg_file, base_dir=None):
    """A detector config as OpenPCDet reads it: `_BASE_CONFIG_` paths relative to its tools/ folder.

    The base folder is `base_dir`, else the folder that holds the config's `cfgs/` tree (OpenPCDet/tools for
    stock configs, the project root for ours), else the working directory.
    """
    cfg_file = Path(cfg_file).resolve()
    if base_dir is None:
        parts = cfg_file.parts
        if "cfgs" in parts[:-1]:
            base_dir = Path(*parts[:len(parts) - 1 - parts[-2::-1].index("cfgs") - 1])
    cwd = os.getcwd()
    try:
        if base_dir is not None:
            os.chdir(base_dir)
        return cfg_from_yaml_file(cfg_file)
    except ConfigError as err:
        raise TransferError(f"{err} (base folder for _BASE_CONFIG_: {base_dir or cwd}; pass --base_dir "
                            "OpenPCDet/tools for a stock OpenPCDet config kept elsewhere)") from None
    finally:
        os.chdir(cwd)


class EncoderStub(nn.Module):
    """The `vfe` and `backbone_3d` of a detector, under the detector's attribute names."""

    def __init__(self, vfe, backbone_3d):
        super().__init__()
        self.vfe = vfe
        self.backbone_3d = backbone_3d


def grid_of(data_cfg):
    """(point_cloud_range float32[6], voxel_size, grid_size int64[3]) as OpenPCDet's DataProcessor sets them."""
    pcr = np.array(data_cfg.POINT_CLOUD_RANGE, dtype=np.float32)
    voxel_size = None
    for step in data_cfg.get("DATA_PROCESSOR", []) or []:
        if step.get("NAME") in GRID_STEPS:
            voxel_size = step.VOXEL_SIZE  # the last such step wins, as in OpenPCDet
    if voxel_size is None:
        raise TransferError("DATA_CONFIG.DATA_PROCESSOR has no transform_points_to_voxels step: cannot size the "
                            "encoder's grid")
    grid = np.round((pcr[3:6] - pcr[0:3]) / np.array(voxel_size, dtype=np.float32)).astype(np.int64)
    return pcr, voxel_size, grid


def build_encoder(det_cfg, vfe_classes, backbone_classes, source="the project"):
    """The detector's VFE and BACKBONE_3D built with the given registries, as OpenPCDet's builders call them."""
    model_cfg, data_cfg = det_cfg.MODEL, det_cfg.DATA_CONFIG
    for key, classes in (("VFE", vfe_classes), ("BACKBONE_3D", backbone_classes)):
        if key not in model_cfg:
            raise TransferError(f"MODEL.{key} is missing: this is not a voxel detector config")
        if model_cfg[key].NAME not in classes:
            raise TransferError(f"MODEL.{key}.NAME = {model_cfg[key].NAME!r} is not among {source}'s classes "
                                f"{sorted(classes)}" + ("" if source == "OpenPCDet" else
                                                        "; install OpenPCDet to check other encoders"))
    pcr, voxel_size, grid = grid_of(data_cfg)
    num_features = len(data_cfg.POINT_FEATURE_ENCODING.used_feature_list)
    vfe = vfe_classes[model_cfg.VFE.NAME](model_cfg=model_cfg.VFE, num_point_features=num_features,
                                          point_cloud_range=pcr, voxel_size=voxel_size, grid_size=grid,
                                          depth_downsample_factor=None)
    backbone = backbone_classes[model_cfg.BACKBONE_3D.NAME](
        model_cfg=model_cfg.BACKBONE_3D, input_channels=vfe.get_output_feature_dim(), grid_size=grid,
        voxel_size=voxel_size, point_cloud_range=pcr)
    return EncoderStub(vfe, backbone)


def encoder_registries(builder="auto"):
    """(vfe classes, backbone_3d classes, source name): OpenPCDet's when available (builder auto/openpcdet),
    else the project's."""
    if builder not in ("auto", "openpcdet", "project"):
        raise ValueError(f"builder {builder!r}: auto, openpcdet or project")
    if builder != "project":
        from .compat import openpcdet
        if openpcdet.available():
            vfe, backbones = openpcdet.encoder_registries()
            return vfe, backbones, "OpenPCDet"
        if builder == "openpcdet":
            raise TransferError(f"OpenPCDet is not usable here: {openpcdet.unavailable_reason()}")
    from .models import BACKBONES_3D, VFES
    return VFES, BACKBONES_3D, "the project"


def _group(keys):
    """'bevmae_decoder.* (11), vfe.* (1), global_step (1)' for a list of state-dict keys."""
    counts = Counter(_prefix(k) + (".*" if "." in k else "") for k in keys)
    return ", ".join(f"{name} ({n})" for name, n in counts.items())


def _known_features(ckpt, state):
    """The checkpoint's input feature names when they can be found without asking, else None."""
    try:
        return find_pretrain_features(ckpt, state)[0]
    except (TransferError, ConfigError, OSError):
        return None


def check_transfer(ckpt, cfg_file, base_dir=None, builder="auto", out=print, max_lines=30):
    """Print what `ckpt` gives the encoder of the detector config `cfg_file`; returns 0 only if every encoder
    weight would be updated, 1 otherwise."""
    det_cfg = load_detector_config(cfg_file, base_dir)
    vfe_classes, backbone_classes, source = encoder_registries(builder)
    stub = build_encoder(det_cfg, vfe_classes, backbone_classes, source)
    target = stub.state_dict()
    state = load_checkpoint(ckpt)
    ckpt_state = state["model_state"]
    plan = plan_transfer(target, ckpt_state, spconv_weight_keys(stub))

    model_cfg = det_cfg.MODEL
    features = list(det_cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    bias = model_cfg.BACKBONE_3D.get("USE_BIAS", None)
    out(f"checkpoint: {ckpt}")
    out(f"  version {state.get('version')}, epoch {state.get('epoch')}; encoder: "
        f"{format_encoder(describe_encoder(ckpt_state))}")
    out(f"detector:   {cfg_file} (MODEL.NAME {model_cfg.get('NAME')})")
    out(f"  VFE {model_cfg.VFE.NAME}, BACKBONE_3D {model_cfg.BACKBONE_3D.NAME}"
        + (f" USE_BIAS {bias}" if bias is not None else "")
        + f", {len(features)} point features {features}; built with {source}'s classes")
    out(f"  encoder: {format_encoder(describe_encoder(target))}")

    out("what would load (by name and shape):")
    for prefix, (done, total) in plan.per_prefix(ENCODER_PREFIXES).items():
        out(f"  {prefix}: {done}/{total}" + ("  (no weights)" if total == 0 else ""))
    converted = plan.with_status("convert")
    if converted:
        out(f"spconv 1.x layouts: {len(converted)} weights stored as [kD,kH,kW,in,out], converted on load "
            "(OpenPCDet's loader and ours):")
        for e in converted[:max_lines]:
            out(f"  {e.key}: {e.found} -> {e.expected}")
    ckpt_features = _known_features(ckpt, state)
    mismatched = plan.with_status("mismatch")
    if mismatched:
        out(f"shape mismatches: {len(mismatched)}")
        for e in mismatched[:max_lines]:
            why = ""
            if e.key == FIRST_LAYER_KEY and e.expected and e.found and e.expected[:-1] == e.found[:-1]:
                named = input_channel_order(ckpt_features) if ckpt_features else None
                named = f" {named}" if named and len(named) == e.found[-1] else ""
                why = (f"  (the last dim is the number of point features: the detector feeds {e.expected[-1]} "
                       f"{input_channel_order(features)}, the checkpoint was pre-trained on {e.found[-1]}{named})")
            out(f"  {e.key}: detector {e.expected}, checkpoint {e.found}{why}")
    missing = plan.with_status("missing")
    if missing:
        out(f"missing from the checkpoint: {len(missing)}")
        for e in missing[:max_lines]:
            out(f"  {e.key}: detector {e.expected}")
    for lst in (converted, mismatched, missing):
        if len(lst) > max_lines:
            out(f"  ... ({len(lst) - max_lines} more)")
    unused = [k for k, _ in plan.unexpected]
    if unused:
        out(f"checkpoint weights the encoder does not use: {len(unused)}: {_group(unused)}")
        dropped_bb = [k for k in unused if k.startswith("backbone_3d.")]
        if dropped_bb and all(k.endswith(".bias") and k.split(".")[-2] in ("conv1", "conv2") for k in dropped_bb):
            out(f"  note: the checkpoint's {len(dropped_bb)} block biases are dropped (the detector's encoder has "
                "USE_BIAS: False); pre-train with USE_BIAS: False for this detector, e.g. "
                "cfgs/nuscenes/bevmae_transfusion_lidar.yaml")
        elif dropped_bb:
            out(f"  note: {len(dropped_bb)} backbone_3d weights of the checkpoint have no place in this encoder")
    if ckpt_features is not None:
        theirs, ours = input_channel_order(ckpt_features), input_channel_order(features)
        if theirs != ours and len(theirs) == len(ours):
            out(f"warning: the checkpoint's input channels are {theirs}, the detector feeds {ours}: weights for "
                "a channel learnt on one feature would read another. Export the shared features with "
                "tools/export_pretrained.py --keep_features and use the same used_feature_list in the detector")

    bad = plan.not_updated()
    total = len(plan.entries)
    if bad:
        for hint in mismatch_hints(plan, target, ckpt_state, det_features=features, ckpt_features=ckpt_features,
                                   ckpt=ckpt):
            out(f"hint: {hint}")
        out(f"RESULT: FAIL - {len(bad)} of {total} encoder weights would keep their initial values")
        return 1
    out(f"RESULT: OK - all {total} encoder weights load")
    return 0


# ----------------------------------------------------------------------------------------------------------
# export_pretrained: backbone-only checkpoints


def input_channel_order(used_feature_list):
    """The input channels OpenPCDet's absolute_coordinates_encoding produces: x, y, z, then the other used
    features in order."""
    used = list(used_feature_list)
    return list(XYZ) + [f for f in used if f not in XYZ]


def parse_feature_list(text):
    return [f.strip() for f in str(text).split(",") if f.strip()]


_PROJECT_ROOT = Path(__file__).resolve().parents[1]


def _features_from_cfg(cfg_file):
    """used_feature_list of a pre-training config; `_BASE_CONFIG_: cfgs/...` also resolves from the project root,
    so the copy tools/train.py leaves in a run folder reads from anywhere."""
    try:
        cfg = cfg_from_yaml_file(cfg_file)
    except ConfigError:
        cfg = load_detector_config(cfg_file, base_dir=_PROJECT_ROOT)
    from .schema import apply_columns

    apply_columns(cfg.DATA_CONFIG)
    return list(cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)


LOGGED_FEATURES = "cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list: "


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


def export_backbone(ckpt, out_path, keep_features=None, feature_list=None, pretrain_cfg=None, out=print,
                    zero_new_features=False):
    """Write a checkpoint holding only `backbone_3d.*` (plus version), optionally with the first layer's input
    channels reduced / reordered to `keep_features`. With `zero_new_features`, features of `keep_features` the
    checkpoint was not pre-trained on get zero weights: the first layer then computes exactly what it learnt, and
    fine-tuning trains the new channels from zero. Returns the written state."""
    state = load_checkpoint(ckpt)
    source = state["model_state"]
    backbone = OrderedDict((k, v) for k, v in source.items() if k.startswith("backbone_3d."))
    if not backbone:
        raise TransferError(f"{ckpt}: no backbone_3d.* weights (keys start with "
                            f"{sorted({_prefix(k) for k in source})})")
    dropped = [k for k in source if not k.startswith("backbone_3d.")]
    first = backbone.get(FIRST_LAYER_KEY)
    if first is None:
        raise TransferError(f"{ckpt}: {FIRST_LAYER_KEY} is missing; not a stock VoxelBackBone8x / "
                            "VoxelResBackBone8x encoder")
    layout = _kernel_layout(tuple(first.shape), 16)
    if layout is None:
        raise TransferError(f"{FIRST_LAYER_KEY} has shape {tuple(first.shape)}: neither KRSC [16,3,3,3,C] nor "
                            "spconv 1.x [3,3,3,C,16]")
    channel_dim = 4 if layout == "krsc" else 3
    in_channels = first.shape[channel_dim]

    features, origin = find_pretrain_features(ckpt, state, pretrain_cfg, feature_list)
    channels = input_channel_order(features) if features else None
    if channels is not None and len(channels) != in_channels:
        raise TransferError(f"the pre-training features {features} (from {origin}) give {len(channels)} input "
                            f"channels, but {FIRST_LAYER_KEY} takes {in_channels}: pass the right "
                            "--pretrain_cfg / --feature_list")
    first_before = tuple(first.shape)
    if keep_features:
        keep = list(keep_features)
        if channels is None:
            raise TransferError("--keep_features needs the pre-training feature list (the names of the first "
                                "layer's input channels): pass --pretrain_cfg CFG or --feature_list x,y,z,...")
        if len(set(keep)) != len(keep):
            raise TransferError(f"--keep_features {keep}: a feature is listed twice")
        if not set(XYZ) <= set(keep):
            raise TransferError(f"--keep_features {keep}: OpenPCDet's point encoding always feeds x, y, z; keep them")
        absent = [f for f in keep if f not in channels]
        if absent and not zero_new_features:
            raise TransferError(f"--keep_features: {absent} not among the pre-training features {channels}; to feed "
                                "them to the detector with zero-initialised weights (the first layer then computes "
                                "what it was pre-trained to, and fine-tuning trains the new channels), add "
                                "--zero_new_features")
        new_channels = input_channel_order(keep)
        zero = torch.zeros_like(first.select(channel_dim, 0))
        columns = [first.select(channel_dim, channels.index(f)) if f in channels else zero for f in new_channels]
        backbone[FIRST_LAYER_KEY] = torch.stack(columns, dim=channel_dim).contiguous()
        channels = new_channels

    version = state.get("version") or f"pcdet_bevmae+{__version__}"
    exported = {"model_state": backbone, "version": version,
                "used_feature_list": list(channels) if channels is not None else None}
    save_checkpoint(exported, out_path)

    params = sum(v.numel() for v in backbone.values() if v.is_floating_point())
    out(f"exported {out_path}")
    out(f"  from {ckpt} (version {state.get('version')}, epoch {state.get('epoch')})")
    out(f"  encoder: {format_encoder(describe_encoder(backbone))}; {len(backbone)} backbone_3d keys, "
        f"{params:,} values")
    if features:
        out(f"  pre-training features (from {origin}): {input_channel_order(features)}")
    if keep_features:
        out(f"  first layer {FIRST_LAYER_KEY}: {first_before} -> {tuple(backbone[FIRST_LAYER_KEY].shape)}, "
            f"input channels {channels}")
        if absent:
            out(f"  zero-initialised input channels (not pre-trained): {absent}")
    else:
        out(f"  first layer {FIRST_LAYER_KEY}: {first_before} (unchanged)")
    if dropped:
        out(f"  left out {len(dropped)} keys: {_group(dropped)}")
    return exported
