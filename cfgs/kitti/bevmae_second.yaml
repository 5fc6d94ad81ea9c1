# BEV-MAE pre-training of the encoder of OpenPCDet's KITTI VoxelNet family: kitti_models/second.yaml,
# pv_rcnn.yaml, voxel_rcnn_car.yaml and second_iou.yaml. All four build the same encoder from the same data config
# (MeanVFE, VoxelBackBone8x, HeightCompression 256; 4 point features x, y, z, intensity; [0, -40, -3, 70.4, 40, 1],
# 0.05 x 0.05 x 0.1 m voxels; camera-2 field of view), so one checkpoint serves them all: its 72 backbone_3d
# tensors load into each (tools/check_transfer.py). BEV cells 8 x 0.05 = 0.4 m. Recipe as
# cfgs/waymo/bevmae_pretrain_voxelnet.yaml. Written out in full (one _BASE_CONFIG_ level) so that OpenPCDet's own
# cfg_from_yaml_file, which does not follow a base's base, loads it too.
#   python tools/train.py --cfg_file cfgs/kitti/bevmae_second.yaml        # data/kitti, ImageSets/train.txt
#   python tools/train.py --cfg_file cfgs/kitti/bevmae_second.yaml --set DATA_CONFIG.DATA_SPLIT.train training,testing
CLASS_NAMES: ['Car', 'Pedestrian', 'Cyclist']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/kitti_dataset.yaml

MODEL:
    NAME: BEVMAE

    VFE:
        NAME: PointTokenVFE
        POINT_TOKEN: True

    BACKBONE_3D:
        NAME: VoxelBackBone8x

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
