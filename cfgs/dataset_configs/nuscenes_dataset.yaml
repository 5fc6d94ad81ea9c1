# OpenPCDet's nuScenes layout (10-sweep infos), read without labels. Geometry and point features as
# OpenPCDet's dataset_configs/nuscenes_dataset.yaml; the label-only parts (gt_sampling, class-balanced
# resampling) are off, so infos without gt_boxes pre-train as well.
DATASET: 'NuScenesDataset'
DATA_PATH: 'data/nuscenes'

VERSION: 'v1.0-trainval'
# The key frame plus 9 sweeps, merged with a 5th column = time lag (s).
MAX_SWEEPS: 10
PRED_VELOCITY: True
SET_NAN_VELOCITY_TO_ZEROS: True

DATA_SPLIT: {
    'train': train,
    'test': val
}

INFO_PATH: {
    'train': [nuscenes_infos_10sweeps_train.pkl],
    'test': [nuscenes_infos_10sweeps_val.pkl],
}

POINT_CLOUD_RANGE: [-51.2, -51.2, -5.0, 51.2, 51.2, 3.0]

# CBGS resampling reads the labels; pre-training sees every frame once per epoch.
BALANCED_RESAMPLING: False

# Fraction of bad scans per epoch above which training stops.
MAX_BAD_SAMPLE_FRACTION: 0.1

DATA_AUGMENTOR:
    DISABLE_AUG_LIST: ['placeholder', 'gt_sampling']
    AUG_CONFIG_LIST:
        - NAME: random_world_flip
          ALONG_AXIS_LIST: ['x', 'y']

        - NAME: random_world_rotation
          WORLD_ROT_ANGLE: [-0.3925, 0.3925]

        - NAME: random_world_scaling
          WORLD_SCALE_RANGE: [0.95, 1.05]

POINT_FEATURE_ENCODING: {
    encoding_type: absolute_coordinates_encoding,
    used_feature_list: ['x', 'y', 'z', 'intensity', 'timestamp'],
    src_feature_list: ['x', 'y', 'z', 'intensity', 'timestamp'],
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
      VOXEL_SIZE: [0.1, 0.1, 0.2]
      MAX_POINTS_PER_VOXEL: 10
      MAX_NUMBER_OF_VOXELS: {
        'train': 60000,
        'test': 60000
      }

    - NAME: bev_mae_masking
      MASK_RATIO: 0.7
      BEV_STRIDE: 8
      CELL_SIZE: [0.8, 0.8]
      COORD_TARGET: isotropic   # chosen by docs/transfer_study.md; the paper's normalized squashes height
      DENSITY_TARGET: occupied_volume
