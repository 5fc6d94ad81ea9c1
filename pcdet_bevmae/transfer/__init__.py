"""Pre-trained encoder weights -> detectors.

- `load_pretrained` (load.py): the one loader of pre-trained weights, with a policy: strict (a detector's
  fine-tuning: refuse, before changing anything, when an encoder weight `vfe.*` / `backbone_3d.*` would keep its
  initial value), report (tools/train.py --pretrained_model, MODEL.PRETRAINED_STRICT: False: load what matches)
  or encoder-only (the probe). It logs `loaded/total` per module.
- `check_transfer` (check.py): what a checkpoint gives the encoder of a detector config (tools/check_transfer.py).
- `export_backbone` (export.py): a backbone-only checkpoint, with the first layer's input channels adapted on
  request (tools/export_pretrained.py); features.py names those channels.
- encoder.py: which encoder a state dict holds, and the hints that say why one does not fit a detector.

Which weights load, and how, is decided once, by `checkpoints.weights.plan_transfer` (names, shapes, spconv 1.x
layouts) and applied in memory by `checkpoints.weights.apply_plan`; encoder.py holds the one table of encoder prefixes.

Nothing here imports OpenPCDet or the bridge (`openpcdet/`): the VFE / encoder classes come from the caller
(`openpcdet.bridge.encoder_classes` picks OpenPCDet's when it is installed, else the project's).
"""
from ..checkpoints.weights import (SPCONV1_TO_KRSC, SPCONV1_TO_NATIVE, KeyPlan, TransferPlan, apply_plan,
                              convert_spconv1, plan_transfer, spconv_weight_keys)
from .check import EncoderStub, build_encoder, check_transfer, project_registries
from .encoder import (BEV_ENCODER_PREFIXES, ENCODER_PREFIXES, FIRST_LAYER_KEY, XYZ, PretrainedLoadError,
                      TransferError, describe_encoder, encoder_prefixes_of, first_layer_hint, format_encoder,
                      input_channel_order, mismatch_hints)
from .export import export_backbone
from .features import GUESS_NOTE, find_pretrain_features, guess_features, load_detector_config, stored_features
from .load import POLICIES, LoadReport, load_pretrained

__all__ = [
    "BEV_ENCODER_PREFIXES", "ENCODER_PREFIXES", "FIRST_LAYER_KEY", "GUESS_NOTE", "POLICIES", "SPCONV1_TO_KRSC",
    "SPCONV1_TO_NATIVE", "XYZ", "apply_plan", "build_encoder", "check_transfer", "convert_spconv1",
    "describe_encoder", "encoder_prefixes_of", "EncoderStub", "export_backbone", "find_pretrain_features",
    "first_layer_hint", "format_encoder", "guess_features", "input_channel_order", "KeyPlan",
    "load_detector_config", "load_pretrained", "LoadReport", "mismatch_hints",
    "plan_transfer", "PretrainedLoadError", "project_registries", "spconv_weight_keys", "stored_features",
    "TransferError", "TransferPlan",
]
