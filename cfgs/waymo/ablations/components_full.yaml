# BEV-MAE ablation, Component table, row 'Coord. (w norm) + Density', LT on (paper: 66.70 / 64.25).
# The default recipe: the base config unchanged.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain.yaml
