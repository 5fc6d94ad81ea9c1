# BEV-MAE ablation, Decoder table, row 'Transformer block' (paper: 65.80 / 63.26, cost 1.4x).
# One pre-norm block of multi-head self-attention over 8 x 8-cell windows of the BEV map, then an MLP.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain_paper.yaml

MODEL:
    DECODER:
        TYPE: transformer
        WINDOW_SIZE: 8
        NUM_HEADS: 8
        MLP_RATIO: 4.0

# OpenPCDet's cfg_from_yaml_file follows one _BASE_CONFIG_ level: naming the dataset config here as well gives it
# the same config as this project's loader.
DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml
