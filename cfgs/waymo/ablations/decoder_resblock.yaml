# BEV-MAE ablation, Decoder table, row 'Residual Conv block' (paper: 66.61 / 64.09, cost 1.2x).
# Two 3x3 convs with BatchNorm and an identity shortcut.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain.yaml

MODEL:
    DECODER:
        TYPE: resblock
