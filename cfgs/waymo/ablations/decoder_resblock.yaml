# BEV-MAE ablation, Decoder table, row 'Residual Conv block' (paper: 66.61 / 64.09, cost 1.2x).
# Two 3x3 convs with BatchNorm and an identity shortcut.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain_paper.yaml

MODEL:
    DECODER:
        TYPE: resblock

# OpenPCDet's cfg_from_yaml_file follows one _BASE_CONFIG_ level: naming the dataset config here as well gives it
# the same config as this project's loader.
DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml
