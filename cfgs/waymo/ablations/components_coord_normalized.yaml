# BEV-MAE ablation, Component table, row 'Coord. (w norm)', LT on (paper: 66.20 / 63.71).
# Chamfer on normalized offsets (the default target); no density term.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain_paper.yaml

MODEL:
    LOSS:
        W_COORD: 1.0
        W_DENSITY: 0.0

# OpenPCDet's cfg_from_yaml_file follows one _BASE_CONFIG_ level: naming the dataset config here as well gives it
# the same config as this project's loader.
DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml
