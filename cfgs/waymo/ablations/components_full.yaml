# BEV-MAE ablation, Component table, row 'Coord. (w norm) + Density', LT on (paper: 66.70 / 64.25).
# The default recipe: the base config unchanged.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain_paper.yaml

# OpenPCDet's cfg_from_yaml_file follows one _BASE_CONFIG_ level: naming the dataset config here as well gives it
# the same config as this project's loader.
DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml
