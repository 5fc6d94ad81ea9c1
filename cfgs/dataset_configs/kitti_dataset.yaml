# OpenPCDet's KITTI layout (data/kitti: ImageSets/, training/ and testing/ with velodyne/, calib/, label_2/,
# image_2/), read without labels. Geometry, point features and the field-of-view crop as OpenPCDet's
# dataset_configs/kitti_dataset.yaml (the VoxelNet family: second, pv_rcnn, voxel_rcnn_car, second_iou):
# x 0..70.4 m, y +-40 m, z -3..1 m, 0.05 x 0.05 x 0.1 m voxels -> a 1408 x 1600 x 40 grid (the encoder's 41 z
# layers) and 176 x 200 BEV cells of 0.4 m. gt_sampling and its road planes are off (they read labels).
DATASET: 'KittiDataset'
DATA_PATH: 'data/kitti'

POINT_CLOUD_RANGE: [0, -40, -3, 70.4, 40, 1]

# A split list's name (ImageSets/<name>.txt; test -> testing/), or a folder holding velodyne/ (every scan of it),
# or several: --set DATA_CONFIG.DATA_SPLIT.train training,testing pre-trains on all 7481 + 7518 scans (this
# package's reader only; OpenPCDet's reads one split). The val scans are then among them.
DATA_SPLIT: {
    'train': train,
    'test': val
}

# Read when present (one split name), for the frame ids, image sizes and labels; not needed.
INFO_PATH: {
    'train': [kitti_infos_train.pkl],
    'test': [kitti_infos_val.pkl],
}

SAMPLED_INTERVAL: {
    'train': 1,
    'test': 1
}

GET_ITEM_LIST: ["points"]
# Keep the points that project into camera 2's image, as OpenPCDet's KITTI detectors see them (needs calib/).
FOV_POINTS_ONLY: True
# (height, width) of camera 2's image for frames without image_2/<id>.png or an info that gives it.
IMAGE_SHAPE: [375, 1242]
# True: every info gets `annos` from label_2 + calib (for the probe); pre-training reads no labels.
READ_LABELS: False

# Fraction of bad scans per epoch above which training stops.
MAX_BAD_SAMPLE_FRACTION: 0.1

DATA_AUGMENTOR:
    DISABLE_AUG_LIST: ['placeholder', 'gt_sampling']
    AUG_CONFIG_LIST:
        - NAME: random_world_flip
          ALONG_AXIS_LIST: ['x']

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
        'test': False
      }

    - NAME: transform_points_to_voxels
      VOXEL_SIZE: [0.05, 0.05, 0.1]
      MAX_POINTS_PER_VOXEL: 5
      MAX_NUMBER_OF_VOXELS: {
        'train': 16000,
        'test': 40000
      }

    - NAME: bev_mae_masking
      MASK_RATIO: 0.7
      BEV_STRIDE: 8
      CELL_SIZE: [0.4, 0.4]
      COORD_TARGET: isotropic   # chosen by docs/transfer_study.md; the paper's normalized squashes height
      DENSITY_TARGET: occupied_volume
