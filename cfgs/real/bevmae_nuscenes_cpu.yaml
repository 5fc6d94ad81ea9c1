# A CPU-sized BEV-MAE run on real nuScenes scans (one sweep per frame): the demo config's model and geometry
# (cfgs/demo/bevmae_demo.yaml: VoxelResBackBone8x, +-25.6 m, 0.2 m voxels, 1.6 m BEV cells, isotropic target, no
# density term) on OpenPCDet-layout nuScenes infos. The transfer study's real frames use it
# (docs/transfer_study.md, `make probe-real-data`): DATA_PATH is one part of a scene split by tools/split_scene.py.
CLASS_NAMES: ['car', 'pedestrian']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/nuscenes_dataset.yaml
    DATA_PATH: 'data/real0916_test/labelled'
    VERSION: 'v1.0-mini'
    MAX_SWEEPS: 1
    INFO_PATH: {
        'train': [nuscenes_infos_1sweeps_train.pkl],
        'test': [nuscenes_infos_1sweeps_val.pkl],
    }
    POINT_CLOUD_RANGE: [-25.6, -25.6, -5.0, 25.6, 25.6, 3.0]
    DATA_PROCESSOR:
        - NAME: mask_points_and_boxes_outside_range
          REMOVE_OUTSIDE_BOXES: True

        - NAME: shuffle_points
          SHUFFLE_ENABLED: {
            'train': True,
            'test': True
          }

        - NAME: transform_points_to_voxels
          VOXEL_SIZE: [0.2, 0.2, 0.2]
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {
            'train': 40000,
            'test': 40000
          }

        - NAME: bev_mae_masking
          MASK_RATIO: 0.7
          BEV_STRIDE: 8
          CELL_SIZE: [1.6, 1.6]
          COORD_TARGET: isotropic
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
        W_DENSITY: 0.0

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 72

    OPTIMIZER: adam_onecycle
    LR: 0.003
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
