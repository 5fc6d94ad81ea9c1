# BEV-MAE ablation, Component table, row 'Density', LT on (paper: 65.80 / 63.27).
# Density term only (DENSITY_TARGET: occupied_volume, the default); no Chamfer term.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain_paper.yaml

MODEL:
    LOSS:
        W_COORD: 0.0
        W_DENSITY: 1.0

# OpenPCDet's cfg_from_yaml_file follows one _BASE_CONFIG_ level: naming the dataset config here as well gives it
# the same config as this project's loader.
DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml
