# BEV-MAE pre-training on Waymo and nuScenes together (as the paper's best transfer results), for the encoder of
# OpenPCDet's waymo_models/centerpoint.yaml: VoxelResBackBone8x with biases, 0.1 x 0.1 x 0.15 m voxels, +-75.2 m,
# 0.8 m BEV cells. One voxel geometry and xyz only across datasets (intensity scales differ: tanh'd on Waymo,
# 0-255 on nuScenes); each source keeps its own reader, splits, sweeps and augmentation.
# nuScenes points are in the lidar frame (about 1.8 m above the ground), Waymo's in the vehicle frame (ground at
# z = 0): SHIFT_COOR lifts nuScenes so that both grounds sit at z = 0.
# WEIGHT = draws of each frame per epoch: Waymo 158k frames every 5th = ~31.7k, nuScenes 28k train frames;
# 1 and 1 give about even shares.
CLASS_NAMES: ['Vehicle', 'Pedestrian', 'Cyclist']

DATA_CONFIG:
    DATASET: 'CombinedDataset'
    DATA_PATH: 'data'
    POINT_CLOUD_RANGE: [-75.2, -75.2, -2, 75.2, 75.2, 4]

    SOURCES:
        - NAME: waymo
          _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml
          WEIGHT: 1.0

        - NAME: nuscenes
          _BASE_CONFIG_: cfgs/dataset_configs/nuscenes_dataset.yaml
          WEIGHT: 1.0
          SHIFT_COOR: [0.0, 0.0, 1.8]

    # Fraction of bad scans per epoch above which training stops.
    MAX_BAD_SAMPLE_FRACTION: 0.1

    POINT_FEATURE_ENCODING: {
        encoding_type: absolute_coordinates_encoding,
        used_feature_list: ['x', 'y', 'z'],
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

MODEL:
    NAME: BEVMAE

    VFE:
        NAME: PointTokenVFE
        POINT_TOKEN: True

    BACKBONE_3D:
        NAME: VoxelResBackBone8x

    MAP_TO_BEV:
        NAME: HeightCompression
        NUM_BEV_FEATURES: 256

    DECODER:
        NAME: BEVMAEDecoder
        TYPE: conv3x3
        NUM_PRED_POINTS: 20
        SPARSE: auto

    LOSS:
        W_COORD: 1.0
        W_DENSITY: 0.0   # no density term, chosen by docs/transfer_study.md; the paper's: 1.0

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 4
    NUM_EPOCHS: 20

    OPTIMIZER: adam_onecycle
    LR: 0.0003
    WEIGHT_DECAY: 0.01
    MOMENTUM: 0.9

    MOMS: [0.95, 0.85]
    PCT_START: 0.4
    DIV_FACTOR: 10
    DECAY_STEP_LIST: [35, 45]
    LR_DECAY: 0.1
    LR_CLIP: 0.0000001

    LR_WARMUP: False
    WARMUP_EPOCH: 1

    GRAD_NORM_CLIP: 10
