# BEV-MAE ablation, Masking-strategy table, row 'Voxel masking' (paper: 66.63 / 64.16, 12.6 GB, 1.4x).
# 70% of the non-empty fine voxels leave the input; a sparse inverse-conv decoder predicts the points of
# each masked voxel (offsets / voxel size), scored with the same Chamfer distance.
# MAP_TO_BEV stays from the base config but is not used.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain_paper.yaml

# OpenPCDet's cfg_from_yaml_file follows one _BASE_CONFIG_ level: naming the dataset config here as well gives it
# the same config as this project's loader.
# DATA_PROCESSOR is a list, and lists replace the base's wholesale: the steps of cfgs/dataset_configs/
# waymo_dataset.yaml are restated, only the masking step differs.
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

        - NAME: voxel_mae_masking
          MASK_RATIO: 0.7
          COORD_TARGET: normalized

MODEL:
    NAME: VoxelMAE

    VFE:
        NAME: MeanVFE
        POINT_TOKEN: False

    DECODER:
        NAME: VoxelMAEDecoder
        TYPE: sparse_inverse
        NUM_PRED_POINTS: 5

    LOSS:
        W_COORD: 1.0
        W_DENSITY: 0.0
