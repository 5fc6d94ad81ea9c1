# BEV-MAE pre-training of the encoder of OpenPCDet's waymo_models/centerpoint.yaml
# (VoxelResBackBone8x with biases, 0.1 x 0.1 x 0.15 m voxels, +-75.2 m; 0.8 m BEV cells).
CLASS_NAMES: ['Vehicle', 'Pedestrian', 'Cyclist']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml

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
