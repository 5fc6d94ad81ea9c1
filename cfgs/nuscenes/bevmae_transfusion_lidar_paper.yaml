# The paper's recipe for BEV-MAE pre-training of the encoder of OpenPCDet's nuscenes_models/transfusion_lidar.yaml:
# cfgs/nuscenes/bevmae_transfusion_lidar.yaml with the paper's reconstruction target written out (COORD_TARGET:
# normalized, offsets / (cell_x, cell_y, range height), and W_DENSITY: 1), whatever the shipped default is.
# The paper's (arXiv 2212.05758): BEV-cell masking at ratio 0.7, the learnable point token, one 3x3 conv decoder,
# 20 predicted points per masked cell, Chamfer on offsets to the cell centre with x, y divided by the cell size,
# Smooth-L1 on the points of a cell per occupied volume, Adam one-cycle at lr 3e-4 with a batch of 4, a key frame
# and 9 sweeps. Not fixed by the paper, so this project's reading: TransFusion-L's grid (neither the paper nor the
# official code has a nuScenes pre-training config), z divided by the range's height, masks drawn per sample, every
# point of a cell, the occupied volume as occupied fine voxels x one voxel's volume (DENSITY_TARGET:
# occupied_volume; the official code computes another density, DENSITY_TARGET: official), loss weights 1 and 1,
# and the other optimizer keys (the official Waymo config's). docs/pretraining.md, "What the *_paper.yaml configs
# take from the paper", has the table.
# One _BASE_CONFIG_ level only (the dataset config), so OpenPCDet's cfg_from_yaml_file reads it too.
CLASS_NAMES: ['car', 'truck', 'construction_vehicle', 'bus', 'trailer',
              'barrier', 'motorcycle', 'bicycle', 'pedestrian', 'traffic_cone']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/nuscenes_dataset.yaml
    POINT_CLOUD_RANGE: [-54.0, -54.0, -5.0, 54.0, 54.0, 3.0]

    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {
            'train': True,
            'test': True
          }

        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.075, 0.075, 0.2]
          MAX_POINTS_PER_VOXEL: 10
          MAX_NUMBER_OF_VOXELS: {
            'train': 120000,
            'test': 160000
          }

        - NAME: bev_mae_masking
          MASK_RATIO: 0.7
          BEV_STRIDE: 8
          CELL_SIZE: [0.6, 0.6]
          COORD_TARGET: normalized
          DENSITY_TARGET: occupied_volume

MODEL:
    NAME: BEVMAE

    VFE:
        NAME: PointTokenVFE
        POINT_TOKEN: True

    BACKBONE_3D:
        NAME: VoxelResBackBone8x
        USE_BIAS: False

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
        W_DENSITY: 1.0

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
