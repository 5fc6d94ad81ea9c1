# A pre-training variant of cfgs/demo/bevmae_demo.yaml for the fine-tuning ablations (make probe-ablations), for
# this project's tools/train.py (OpenPCDet's config loader follows one _BASE_CONFIG_ level, this one two).
# Lists replace: a variant that changes the masking step restates DATA_CONFIG.DATA_PROCESSOR.
_BASE_CONFIG_: cfgs/demo/bevmae_demo.yaml
# The shared point token off: masked voxels leave the encoder input.

MODEL:
    VFE:
        POINT_TOKEN: False
