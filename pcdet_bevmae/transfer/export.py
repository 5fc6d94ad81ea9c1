"""Backbone-only checkpoints, with the first layer's input channels adapted on request (tools/export_pretrained.py)."""
from collections import OrderedDict

import torch

from ..checkpoints.files import checkpoint_dict, load_checkpoint, save_checkpoint
from ..checkpoints.provenance import provenance_entries
from ..checkpoints.weights import top_module
from ..models.encoders import FIRST_LAYER_CHANNELS
from .encoder import (FIRST_LAYER_KEY, XYZ, TransferError, describe_encoder, format_encoder, group_keys,
                      input_channel_order, kernel_layout)
from .features import find_pretrain_features


# The children of OpenPCDet's VoxelBackBone8x / VoxelResBackBone8x. Anything else under backbone_3d. (the official
# BEV-MAE release keeps its mask_token, decoder, coor_conv and num_conv there) is not the encoder's.
ENCODER_CHILDREN = ("conv_input", "conv1", "conv2", "conv3", "conv4", "conv_out")


def is_encoder_key(key):
    parts = key.split(".")
    return len(parts) > 2 and parts[0] == "backbone_3d" and parts[1] in ENCODER_CHILDREN


def _backbone_of(ckpt, source):
    """(the encoder's backbone_3d.* weights, the first layer's channel dim) of a checkpoint's model_state."""
    backbone = OrderedDict((k, v) for k, v in source.items() if is_encoder_key(k))
    if not backbone:
        raise TransferError(f"{ckpt}: no backbone_3d.* weights (keys start with "
                            f"{sorted({top_module(k) for k in source})})")
    first = backbone.get(FIRST_LAYER_KEY)
    if first is None:
        raise TransferError(f"{ckpt}: {FIRST_LAYER_KEY} is missing; not a stock VoxelBackBone8x / "
                            "VoxelResBackBone8x encoder")
    layout = kernel_layout(tuple(first.shape), FIRST_LAYER_CHANNELS)
    if layout is None:
        raise TransferError(f"{FIRST_LAYER_KEY} has shape {tuple(first.shape)}: neither KRSC "
                            f"[{FIRST_LAYER_CHANNELS},3,3,3,C] nor spconv 1.x [3,3,3,C,{FIRST_LAYER_CHANNELS}]")
    return backbone, 4 if layout == "krsc" else 3


def _check_keep(keep, channels, zero_new_features):
    """The features of `keep` the checkpoint was not pre-trained on; refuses a request that cannot be met."""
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
                            "what it was pre-trained to compute, and fine-tuning trains the new channels), add "
                            "--zero_new_features")
    return absent


def _select_channels(first, channel_dim, channels, new_channels):
    """The first layer's weight with its input channels `new_channels` (named from `channels`; others zero)."""
    zero = torch.zeros_like(first.select(channel_dim, 0))
    columns = [first.select(channel_dim, channels.index(f)) if f in channels else zero for f in new_channels]
    return torch.stack(columns, dim=channel_dim).contiguous()


def _print_export(out, ckpt, out_path, state, exported, summary):
    backbone = exported["model_state"]
    features, origin, first_before, channels, absent, dropped = summary
    params = sum(v.numel() for v in backbone.values() if v.is_floating_point())
    out(f"exported {out_path}")
    out(f"  from {ckpt} (version {state.get('version')}, epoch {state.get('epoch')})")
    out(f"  encoder: {format_encoder(describe_encoder(backbone))}; {len(backbone)} backbone_3d keys, "
        f"{params:,} values")
    if features:
        out(f"  pre-training features (from {origin}): {input_channel_order(features)}")
    else:
        out("  pre-training features: unknown (the checkpoint stores none; --feature_list names them)")
    if absent is not None:
        out(f"  first layer {FIRST_LAYER_KEY}: {first_before} -> {tuple(backbone[FIRST_LAYER_KEY].shape)}, "
            f"input channels {channels}")
        if absent:
            out(f"  zero-initialised input channels (not pre-trained): {absent}")
    else:
        out(f"  first layer {FIRST_LAYER_KEY}: {first_before} (unchanged)")
    if dropped:
        out(f"  left out {len(dropped)} keys: {group_keys(dropped)}")
        inside = [k.split(".", 1)[1] for k in dropped if k.startswith("backbone_3d.")]
        if inside:
            out(f"  of them under backbone_3d. but not the encoder's: {group_keys(inside)}")


def export_backbone(ckpt, out_path, keep_features=None, feature_list=None, pretrain_cfg=None, out=print,
                    zero_new_features=False):
    """Write a checkpoint holding only the encoder's `backbone_3d.*` weights (plus version and provenance), optionally with the first layer's input
    channels reduced / reordered to `keep_features`. With `zero_new_features`, features of `keep_features` the
    checkpoint was not pre-trained on get zero weights: the first layer then computes exactly what it learnt, and
    fine-tuning trains the new channels from zero. Returns the written state."""
    state = load_checkpoint(ckpt)
    source = state["model_state"]
    backbone, channel_dim = _backbone_of(ckpt, source)
    dropped = [k for k in source if k not in backbone]
    first = backbone[FIRST_LAYER_KEY]
    in_channels = first.shape[channel_dim]

    features, origin = find_pretrain_features(ckpt, state, pretrain_cfg, feature_list)
    channels = input_channel_order(features) if features else None
    if channels is not None and len(channels) != in_channels:
        raise TransferError(f"the pre-training features {features} (from {origin}) give {len(channels)} input "
                            f"channels, but {FIRST_LAYER_KEY} takes {in_channels}: pass the right "
                            "--pretrain_cfg / --feature_list")
    first_before, absent = tuple(first.shape), None
    if keep_features:
        keep = list(keep_features)
        try:
            absent = _check_keep(keep, channels, zero_new_features)
        except TransferError as err:
            raise TransferError(f"{err} (pre-training features from {origin})" if features else str(err)) from None
        new_channels = input_channel_order(keep)
        backbone[FIRST_LAYER_KEY] = _select_channels(first, channel_dim, channels, new_channels)
        channels = new_channels

    # The pre-training config (its feature list is the source's, before --keep_features).
    config = state.get("config") if isinstance(state.get("config"), dict) else None
    entries = provenance_entries(config, list(channels) if channels is not None else None,
                                 describe_encoder(backbone)["name"])
    exported = checkpoint_dict(backbone, entries, version=state.get("version"))
    save_checkpoint(exported, out_path)
    _print_export(out, ckpt, out_path, state, exported, (features, origin, first_before, channels, absent, dropped))
    return exported
