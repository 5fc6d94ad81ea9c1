"""What a checkpoint gives the encoder of a detector config, built without data (tools/check_transfer.py)."""
from torch import nn

from ..config import ConfigError
from ..checkpoints.files import load_checkpoint
from ..checkpoints.weights import plan_transfer, spconv_weight_keys
from ..geometry import GeometryError, grid_of
from .encoder import (ENCODER_PREFIXES, FIRST_LAYER_KEY, TransferError, describe_encoder, format_encoder, group_keys,
                      input_channel_order, mismatch_hints)
from .features import find_pretrain_features, load_detector_config


class EncoderStub(nn.Module):
    """The `vfe` and `backbone_3d` of a detector, under the detector's attribute names."""

    def __init__(self, vfe, backbone_3d):
        super().__init__()
        self.vfe = vfe
        self.backbone_3d = backbone_3d


def project_registries():
    """(vfe classes, backbone_3d classes, source name) of the project's own layer-for-layer copies."""
    from ..models import BACKBONES_3D, VFES

    return VFES, BACKBONES_3D, "the project"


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
    try:
        pcr, voxel_size, grid = grid_of(data_cfg)
    except GeometryError as err:
        raise TransferError(str(err)) from None
    num_features = len(data_cfg.POINT_FEATURE_ENCODING.used_feature_list)
    vfe = vfe_classes[model_cfg.VFE.NAME](model_cfg=model_cfg.VFE, num_point_features=num_features,
                                          point_cloud_range=pcr, voxel_size=voxel_size, grid_size=grid,
                                          depth_downsample_factor=None)
    backbone = backbone_classes[model_cfg.BACKBONE_3D.NAME](
        model_cfg=model_cfg.BACKBONE_3D, input_channels=vfe.get_output_feature_dim(), grid_size=grid,
        voxel_size=voxel_size, point_cloud_range=pcr)
    return EncoderStub(vfe, backbone)


def _registries(builder):
    if builder == "project":
        return project_registries()
    if isinstance(builder, (tuple, list)) and len(builder) == 3:
        return tuple(builder)
    raise TransferError(f"builder {builder!r}: 'project', or (vfe classes, backbone_3d classes, source name); "
                        "OpenPCDet's classes come from pcdet_bevmae.openpcdet.bridge.encoder_classes")


def _known_features(ckpt, state):
    """The checkpoint's input feature names when they can be found without asking, else None."""
    try:
        return find_pretrain_features(ckpt, state, guess=False)[0]
    except (TransferError, ConfigError, OSError):
        return None


def _print_header(out, ckpt, state, cfg_file, det_cfg, target, source):
    model_cfg = det_cfg.MODEL
    features = list(det_cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    bias = model_cfg.BACKBONE_3D.get("USE_BIAS", None)
    out(f"checkpoint: {ckpt}")
    out(f"  version {state.get('version')}, epoch {state.get('epoch')}; encoder: "
        f"{format_encoder(describe_encoder(state['model_state']))}")
    out(f"detector:   {cfg_file} (MODEL.NAME {model_cfg.get('NAME')})")
    out(f"  VFE {model_cfg.VFE.NAME}, BACKBONE_3D {model_cfg.BACKBONE_3D.NAME}"
        + (f" USE_BIAS {bias}" if bias is not None else "")
        + f", {len(features)} point features {features}; built with {source}'s classes")
    out(f"  encoder: {format_encoder(describe_encoder(target))}")


def _first_layer_why(entry, features, ckpt_features):
    if not (entry.key == FIRST_LAYER_KEY and entry.expected and entry.found
            and entry.expected[:-1] == entry.found[:-1]):
        return ""
    named = input_channel_order(ckpt_features) if ckpt_features else None
    named = f" {named}" if named and len(named) == entry.found[-1] else ""
    return (f"  (the last dim is the number of point features: the detector feeds {entry.expected[-1]} "
            f"{input_channel_order(features)}, the checkpoint was pre-trained on {entry.found[-1]}{named})")


def _print_keys(out, plan, features, ckpt_features, max_lines):
    out("what would load (by name and shape):")
    for prefix, (done, total) in plan.per_prefix(ENCODER_PREFIXES).items():
        out(f"  {prefix}: {done}/{total}" + ("  (no weights)" if total == 0 else ""))
    converted = plan.with_status("convert")
    if converted:
        out(f"spconv 1.x layouts: {len(converted)} weights stored as [kD,kH,kW,in,out], converted on load "
            "(OpenPCDet's loader and ours):")
        for e in converted[:max_lines]:
            out(f"  {e.key}: {e.found} -> {e.expected}")
    mismatched = plan.with_status("mismatch")
    if mismatched:
        out(f"shape mismatches: {len(mismatched)}")
        for e in mismatched[:max_lines]:
            out(f"  {e.key}: detector {e.expected}, checkpoint {e.found}{_first_layer_why(e, features, ckpt_features)}")
    missing = plan.with_status("missing")
    if missing:
        out(f"missing from the checkpoint: {len(missing)}")
        for e in missing[:max_lines]:
            out(f"  {e.key}: detector {e.expected}")
    for lst in (converted, mismatched, missing):
        if len(lst) > max_lines:
            out(f"  ... ({len(lst) - max_lines} more)")


def _print_unused(out, plan):
    unused = [k for k, _ in plan.unexpected]
    if not unused:
        return
    out(f"checkpoint weights the encoder does not use: {len(unused)}: {group_keys(unused)}")
    dropped_bb = [k for k in unused if k.startswith("backbone_3d.")]
    if dropped_bb and all(k.endswith(".bias") and k.split(".")[-2] in ("conv1", "conv2") for k in dropped_bb):
        out(f"  note: the checkpoint's {len(dropped_bb)} block biases are dropped (the detector's encoder has "
            "USE_BIAS: False); pre-train with USE_BIAS: False for this detector, e.g. "
            "cfgs/nuscenes/bevmae_transfusion_lidar.yaml")
    elif dropped_bb:
        out(f"  note: {len(dropped_bb)} backbone_3d weights of the checkpoint have no place in this encoder")


def _print_channel_warning(out, ckpt_features, features):
    if ckpt_features is None:
        return
    theirs, ours = input_channel_order(ckpt_features), input_channel_order(features)
    if theirs != ours and len(theirs) == len(ours):
        out(f"warning: the checkpoint's input channels are {theirs}, the detector feeds {ours}: weights for "
            "a channel learnt on one feature would read another. Export the shared features with "
            "tools/export_pretrained.py --keep_features and use the same used_feature_list in the detector")


def check_transfer(ckpt, cfg_file, base_dir=None, builder="project", out=print, max_lines=30):
    """Print what `ckpt` gives the encoder of the detector config `cfg_file`; returns 0 only if every encoder
    weight would be updated, 1 otherwise.

    `builder` is "project" (the project's encoder classes) or (vfe classes, backbone_3d classes, source name);
    `openpcdet.bridge.check_transfer` also takes "auto" and "openpcdet".
    """
    det_cfg = load_detector_config(cfg_file, base_dir)
    vfe_classes, backbone_classes, source = _registries(builder)
    stub = build_encoder(det_cfg, vfe_classes, backbone_classes, source)
    target = stub.state_dict()
    state = load_checkpoint(ckpt)
    ckpt_state = state["model_state"]
    plan = plan_transfer(target, ckpt_state, spconv_weight_keys(stub))
    features = list(det_cfg.DATA_CONFIG.POINT_FEATURE_ENCODING.used_feature_list)
    ckpt_features = _known_features(ckpt, state)

    _print_header(out, ckpt, state, cfg_file, det_cfg, target, source)
    _print_keys(out, plan, features, ckpt_features, max_lines)
    _print_unused(out, plan)
    _print_channel_warning(out, ckpt_features, features)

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
