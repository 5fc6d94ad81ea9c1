# A CPU-sized BEV-MAE run on the generated demo scenes (`python tools/make_demo_data.py`).
# Same model as cfgs/waymo/bevmae_pretrain.yaml, on a +-25.6 m range with 0.2 m voxels (1.6 m cells),
# every frame used, and a higher learning rate for the short schedule.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain.yaml

DATA_CONFIG:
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

        - NAME: bev_mae_masking
          MASK_RATIO: 0.7
          BEV_STRIDE: 8
          CELL_SIZE: [1.6, 1.6]
          COORD_TARGET: normalized
          DENSITY_TARGET: occupied_volume

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 10
    LR: 0.003
