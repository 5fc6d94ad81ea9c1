# BEV-MAE ablation, Component table, row 'Coord. (w norm) + Density', LT off (paper: 66.49 / 63.99).
# Masked voxels leave the encoder input instead of carrying the learnable point token.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain_paper.yaml

MODEL:
    VFE:
        POINT_TOKEN: False

# OpenPCDet's cfg_from_yaml_file follows one _BASE_CONFIG_ level: naming the dataset config here as well gives it
# the same config as this project's loader.
DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml
