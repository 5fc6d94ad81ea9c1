# BEV-MAE pre-training of the encoder of OpenPCDet's nuscenes_models/cbgs_voxel01_res3d_centerpoint.yaml
# (VoxelResBackBone8x with biases, 0.1 x 0.1 x 0.2 m voxels, +-51.2 m, 10 points per voxel; 0.8 m BEV cells;
# sparse shape [41, 1024, 1024], BEV 128 x 128). MODEL and OPTIMIZATION as cfgs/waymo/bevmae_pretrain.yaml.
# One _BASE_CONFIG_ level only (the dataset config), so OpenPCDet's own cfg_from_yaml_file, which does not
# follow a base's base, reads it too.
CLASS_NAMES: ['car', 'truck', 'construction_vehicle', 'bus', 'trailer',
              'barrier', 'motorcycle', 'bicycle', 'pedestrian', 'traffic_cone']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/nuscenes_dataset.yaml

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
