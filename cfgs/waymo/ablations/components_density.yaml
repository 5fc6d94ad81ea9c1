# BEV-MAE ablation, Component table, row 'Density', LT on (paper: 65.80 / 63.27).
# Density term only (DENSITY_TARGET: occupied_volume, the default); no Chamfer term.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain.yaml

MODEL:
    LOSS:
        W_COORD: 0.0
        W_DENSITY: 1.0
