# BEV-MAE pre-training on a folder of generic 4-column scans (x, y, z, intensity) from a 64-beam lidar, for the
# encoder of OpenPCDet's once_models/centerpoint.yaml (VoxelResBackBone8x with biases, 4 point features,
# 0.1 x 0.1 x 0.2 m voxels, +-75.2 m; 0.8 m BEV cells). Recipe as cfgs/waymo/bevmae_pretrain.yaml.
#   python tools/train.py --cfg_file cfgs/folder/bevmae_pretrain.yaml --set DATA_CONFIG.DATA_PATH /path/to/scans
CLASS_NAMES: ['Car', 'Bus', 'Truck', 'Pedestrian', 'Cyclist']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/folder_dataset.yaml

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
