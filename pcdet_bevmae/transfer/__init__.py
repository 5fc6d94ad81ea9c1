"""Pre-trained encoder weights -> detectors.

- `load_encoder_weights` (load.py): the loader behind every load of pre-trained weights into a detector. It logs
  `loaded/total` per module and refuses, before changing anything, when an encoder weight (`vfe.*`,
  `backbone_3d.*`) would keep its initial value; `strict=False` (MODEL.PRETRAINED_STRICT: False) loads what
  matches instead.
- `check_transfer` (check.py): what a checkpoint gives the encoder of a detector config (tools/check_transfer.py).
- `export_backbone` (export.py): a backbone-only checkpoint, with the first layer's input channels adapted on
  request (tools/export_pretrained.py); features.py names those channels.
- encoder.py: which encoder a state dict holds, and the hints that say why one does not fit a detector.

Which weights load, and how, is decided once, by `engine.weights.plan_transfer` (names, shapes, spconv 1.x
layouts) and applied in memory by `engine.weights.apply_plan`.

Nothing here imports OpenPCDet or `compat`: the VFE / encoder classes come from the caller
(`compat.openpcdet.encoder_classes` picks OpenPCDet's when it is installed, else the project's).
"""
from ..engine.weights import (SPCONV1_TO_KRSC, SPCONV1_TO_NATIVE, KeyPlan, TransferPlan, apply_plan,
                              convert_spconv1, plan_transfer, spconv_weight_keys)
from .check import EncoderStub, build_encoder, check_transfer, project_registries
from .encoder import (ENCODER_PREFIXES, FIRST_LAYER_KEY, XYZ, PretrainedLoadError, TransferError, describe_encoder,
                      encoder_prefixes_of, first_layer_hint, format_encoder, input_channel_order, mismatch_hints)
from .export import export_backbone
from .features import (GUESS_NOTE, find_pretrain_features, guess_features, load_detector_config, parse_feature_list,
                       stored_features)
from .load import load_encoder_weights

__all__ = [
    "ENCODER_PREFIXES", "FIRST_LAYER_KEY", "GUESS_NOTE", "SPCONV1_TO_KRSC", "SPCONV1_TO_NATIVE", "XYZ",
    "EncoderStub", "KeyPlan", "PretrainedLoadError", "TransferError", "TransferPlan", "apply_plan", "build_encoder",
    "check_transfer", "convert_spconv1", "describe_encoder", "encoder_prefixes_of", "export_backbone",
    "find_pretrain_features", "first_layer_hint", "format_encoder", "input_channel_order",
    "load_detector_config", "load_encoder_weights", "mismatch_hints", "parse_feature_list", "plan_transfer",
    "guess_features", "project_registries", "spconv_weight_keys", "stored_features",
]
