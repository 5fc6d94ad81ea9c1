# The paper's recipe on the generated demo scenes: cfgs/demo/bevmae_demo.yaml with the paper's reconstruction
# target written out (COORD_TARGET: normalized, offsets / (cell_x, cell_y, range height), and W_DENSITY: 1),
# whatever the shipped default is. The ablations of make probe-ablations (cfgs/demo/ablations/) start from it.
# Its masking, token, decoder, heads and targets are those of cfgs/waymo/bevmae_pretrain_paper.yaml (what of them is
# the paper's and what this project's reading: there, and docs/pretraining.md); its grid, lr, batch and schedule
# are the demo's, sized for a CPU, not the paper's.
# Written out in full (one _BASE_CONFIG_ level) so that OpenPCDet's cfg_from_yaml_file loads it too.
CLASS_NAMES: ['Vehicle', 'Pedestrian', 'Cyclist']

DATA_CONFIG:
    _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml
    DATA_PATH: 'data/demo'
    POINT_CLOUD_RANGE: [-25.6, -25.6, -2, 25.6, 25.6, 4]
    SAMPLED_INTERVAL: {
        'train': 1,
        'test': 1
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
          VOXEL_SIZE: [0.2, 0.2, 0.15]
          MAX_POINTS_PER_VOXEL: 5
          MAX_NUMBER_OF_VOXELS: {
            'train': 40000,
            'test': 40000
          }

        - NAME: bev_mae_masking
          MASK_RATIO: 0.7
          BEV_STRIDE: 8
          CELL_SIZE: [1.6, 1.6]
          COORD_TARGET: normalized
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
        W_DENSITY: 1.0

OPTIMIZATION:
    BATCH_SIZE_PER_GPU: 2
    NUM_EPOCHS: 10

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
