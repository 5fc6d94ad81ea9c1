# A pre-training variant of cfgs/demo/bevmae_demo.yaml (the default recipe: isotropic target, no density) for the
# fine-tuning ablations (make probe-ablations): the default with one switch changed. OpenPCDet's cfg_from_yaml_file
# follows one _BASE_CONFIG_ level: DATA_CONFIG names the dataset config again and restates the demo's keys of it
# (lists replace wholesale), so both loaders read the same config.
_BASE_CONFIG_: cfgs/demo/bevmae_demo.yaml
# The voxel-masking baseline (VoxelMAE): 70 % of the non-empty voxels removed, their points reconstructed.

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml
    DATA_PATH: 'data/demo'
    POINT_CLOUD_RANGE: [-25.6, -25.6, -2, 25.6, 25.6, 4]
    SAMPLED_INTERVAL: {
        'train': 1,
        'test': 1
    }
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {
            'train': True,
            'test': True
          }

        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.2, 0.2, 0.15]
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {
            'train': 40000,
            'test': 40000
          }

        - NAME: voxel_mae_masking
          MASK_RATIO: 0.7
          COORD_TARGET: isotropic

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
