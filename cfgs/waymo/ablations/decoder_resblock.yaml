# BEV-MAE ablation, Decoder table, row 'Residual Conv block' (paper: 66.61 / 64.09, cost 1.2x).
# Two 3x3 convs with BatchNorm and an identity shortcut.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain_paper.yaml

MODEL:
    DECODER:
        TYPE: resblock

# OpenPCDet's cfg_from_yaml_file follows one _BASE_CONFIG_ level: naming the dataset config here as well gives it
# the same config as this project's loader, and the paper's DATA_PROCESSOR is restated (lists replace wholesale).
DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {
            'train': True,
            'test': True
          }

        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.1, 0.1, 0.15]
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {
            'train': 150000,
            'test': 150000
          }

        - NAME: bev_mae_masking
          MASK_RATIO: 0.7
          BEV_STRIDE: 8
          CELL_SIZE: [0.8, 0.8]
          COORD_TARGET: normalized
          DENSITY_TARGET: occupied_volume
