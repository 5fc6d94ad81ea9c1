# BEV-MAE ablation, Decoder table, row 'One-layer 3x3 Conv' (paper: 66.70 / 64.25, cost 1x).
# The default decoder: the base config unchanged.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain.yaml
