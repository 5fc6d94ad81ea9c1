# BEV-MAE ablation, Component table, row 'Coord. (w norm) + Density', LT off (paper: 66.49 / 63.99).
# Masked voxels leave the encoder input instead of carrying the learnable point token.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain.yaml

MODEL:
    VFE:
        POINT_TOKEN: False
