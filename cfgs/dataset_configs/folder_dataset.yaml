# A folder of generic 4-column scans (x, y, z, intensity; .bin float32 or .npy, searched recursively) from a
# spinning 64-beam lidar, points in the sensor frame (ground about 1.7-2 m below the origin). The geometry is that of
# OpenPCDet's once_dataset.yaml (the 4-feature stock CenterPoint once_models/centerpoint.yaml): +-75.2 m,
# z -5..3 m, 0.1 x 0.1 x 0.2 m voxels -> a 1504 x 1504 x 40 grid (BEV stride 8: 188 x 188 cells of 0.8 m).
# Intensity is read as the files hold it; keep the scale the target detector will be fine-tuned with.
DATASET: 'FolderDataset'
DATA_PATH: 'data/scans'

# The files' columns, in order (a file with other columns: --set DATA_CONFIG.COLUMNS x,y,z,intensity,ring).
COLUMNS: ['x', 'y', 'z', 'intensity']

POINT_CLOUD_RANGE: [-75.2, -75.2, -5.0, 75.2, 75.2, 3.0]

SAMPLED_INTERVAL: {
    'train': 1,
    'test': 1
}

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
    used_feature_list: ['x', 'y', 'z', 'intensity'],
    src_feature_list: ['x', 'y', 'z', 'intensity'],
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
