# OpenPCDet's processed-Waymo layout, label-free. Geometry and features as OpenPCDet's waymo_dataset.yaml.
DATASET: 'WaymoDataset'
DATA_PATH: 'data/waymo'
PROCESSED_DATA_TAG: 'waymo_processed_data_v0_5_0'

POINT_CLOUD_RANGE: [-75.2, -75.2, -2, 75.2, 75.2, 4]

DATA_SPLIT: {
    'train': train,
    'test': val
}

SAMPLED_INTERVAL: {
    'train': 5,
    'test': 1
}

# OpenPCDet's default: points in no-label zones are kept.
DISABLE_NLZ_FLAG_ON_POINTS: True

# Fraction of bad scans per epoch above which training stops.
MAX_BAD_SAMPLE_FRACTION: 0.1

DATA_AUGMENTOR:
    DISABLE_AUG_LIST: ['placeholder', 'gt_sampling']
    AUG_CONFIG_LIST:
        - NAME: random_world_flip
          ALONG_AXIS_LIST: ['x', 'y']

        - NAME: random_world_rotation
          WORLD_ROT_ANGLE: [-0.78539816, 0.78539816]

        - NAME: random_world_scaling
          WORLD_SCALE_RANGE: [0.95, 1.05]

POINT_FEATURE_ENCODING: {
    encoding_type: absolute_coordinates_encoding,
    used_feature_list: ['x', 'y', 'z', 'intensity', 'elongation'],
    src_feature_list: ['x', 'y', 'z', 'intensity', 'elongation'],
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
      COORD_TARGET: isotropic   # chosen by docs/transfer_study.md; the paper's normalized squashes height
      DENSITY_TARGET: occupied_volume
