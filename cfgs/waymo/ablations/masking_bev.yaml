# BEV-MAE ablation, Masking-strategy table, row 'BEV-guided masking' (paper: 66.70 / 64.25, 4.1 GB, 1x).
# The default recipe: the base config unchanged.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain.yaml
