"""What an encoder state dict holds, and why a checkpoint's encoder does not fit a detector's."""
from collections import Counter

from ..checkpoints.weights import shape_of, top_module
from ..models.encoders import FIRST_LAYER_CHANNELS

# The top-level modules of a detector's encoder (what fine-tuning must load), and with its BEV map (what the
# probe reads). backbone_3d always has weights; a parameter-free VFE or map-to-BEV has none.
BACKBONE_PREFIX = "backbone_3d"
ENCODER_PREFIXES = ("vfe", BACKBONE_PREFIX)
BEV_ENCODER_PREFIXES = ENCODER_PREFIXES + ("map_to_bev_module",)
FIRST_LAYER_KEY = "backbone_3d.conv_input.0.weight"
XYZ = ("x", "y", "z")


class TransferError(ValueError):
    """A checkpoint, config or request that cannot give what was asked; the message says what to change."""


class PretrainedLoadError(ValueError):
    """Encoder weights of a detector would not be updated by the pre-trained checkpoint."""


def input_channel_order(used_feature_list):
    """The input channels OpenPCDet's absolute_coordinates_encoding produces: x, y, z, then the other used
    features in order."""
    used = list(used_feature_list)
    return list(XYZ) + [f for f in used if f not in XYZ]


def group_keys(keys):
    """'bevmae_decoder.* (11), vfe.* (1), global_step (1)' for a list of state-dict keys."""
    counts = Counter(top_module(k) + (".*" if "." in k else "") for k in keys)
    return ", ".join(f"{name} ({n})" for name, n in counts.items())


def encoder_prefixes_of(state, prefixes=ENCODER_PREFIXES):
    """The encoder prefixes that hold weights in this state dict (a parameter-free MeanVFE has none)."""
    present = {top_module(k) for k in state}
    return [p for p in prefixes if p in present]


def kernel_layout(weight_shape, out_channels):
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
    first = shape_of(state.get(f"{prefix}conv_input.0.weight"))
    layout = kernel_layout(first, FIRST_LAYER_CHANNELS)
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


def _generic_first_layer_hint(ckpt_in, det_in, det):
    return (f"the checkpoint's first layer takes {ckpt_in} point features, the detector feeds "
            f"{det_in}{f' {det}' if det else ''}: pre-train with the detector's "
            "POINT_FEATURE_ENCODING, or adapt the first layer with tools/export_pretrained.py --keep_features "
            "<the detector's features> --feature_list <the checkpoint's features> (--zero_new_features for "
            "features it was not pre-trained on)")


def first_layer_hint(ckpt_in, det_in, det_features=None, ckpt_features=None, ckpt="CKPT"):
    """Why the first layer does not load (its last dim is the number of point features) and the export that fits
    it to the detector."""
    det = input_channel_order(det_features) if det_features else None
    theirs = input_channel_order(ckpt_features) if ckpt_features else None
    if theirs is None or len(theirs) != ckpt_in or det is None:
        return _generic_first_layer_hint(ckpt_in, det_in, det)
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
                     "bevmae_pretrain_voxelnet.yaml or, for KITTI, cfgs/kitti/bevmae_second.yaml for VoxelBackBone8x, "
                     "cfgs/waymo/bevmae_pretrain.yaml or cfgs/nuscenes/*.yaml for VoxelResBackBone8x)")
    elif model_enc["bias"] and ckpt_enc["bias"] is False:
        hints.append("the checkpoint's encoder has no block biases (pre-trained with USE_BIAS: False) but the "
                     "detector's has: pre-train without USE_BIAS: False, or set MODEL.BACKBONE_3D.USE_BIAS: False "
                     "in the detector config")
    first = next((e for e in plan.entries if e.key == FIRST_LAYER_KEY and e.status == "mismatch"), None)
    if first is not None and model_enc["in_channels"] != ckpt_enc["in_channels"]:
        hints.append(first_layer_hint(ckpt_enc["in_channels"], model_enc["in_channels"], det_features, ckpt_features,
                                      ckpt))
    return hints
