"""Every config key BEV-MAE adds, with its default, its allowed values and its meaning: the one place each is
written. `schema` checks a config against them and fills the defaults; modules take their settings from
`schema.resolve`, the same checks on the part they read.

Masking step (an entry of DATA_CONFIG.DATA_PROCESSOR, after transform_points_to_voxels):
    NAME: bev_mae_masking
    MASK_RATIO: 0.7               fraction of each sample's non-empty BEV cells that is masked, in (0, 1)
    BEV_STRIDE: 8                 fine voxels per BEV cell side; must equal the encoder's BEV stride (8)
    CELL_SIZE: [0.8, 0.8]         optional; if given it must equal BEV_STRIDE * VOXEL_SIZE[:2]
    COORD_TARGET: isotropic       the Chamfer target of a masked point, its offset (dx, dy, dz) to the cell centre
                                  (z: the middle of the range's height) divided per axis by
                                    normalized:  (cell_x, cell_y, range_z)  the paper's and the official code's recipe;
                                                 squashes height range_z / cell_x times (demo 3.75, Waymo 7.5,
                                                 nuScenes 13.3) before the nearest-neighbour pairing
                                    isotropic:   (cell_x, cell_x, cell_x)   one scale on every axis: the pairing sees
                                                 height as it sees x, y; values of order 1 as in normalized
                                    absolute:    (1, 1, 1)                  metres; the pairing of isotropic, the loss
                                                 cell_x^2 times larger (heavier against the density term)
    DENSITY_TARGET: occupied_volume   occupied_volume | official | num_points

Point columns (DATA_CONFIG):
    COLUMNS: None                 FolderDataset only: the names of each file's columns, in order, e.g. x,y,z,intensity
                                  (a list, or one comma-separated string: `--set DATA_CONFIG.COLUMNS x,y,z,intensity`
                                  works with every config although none writes the key). It must hold x, y, z. It
                                  becomes POINT_FEATURE_ENCODING.src_feature_list, and used_feature_list keeps the
                                  config's features that are among the columns, in the config's order (so a 4-column
                                  folder with a 5-feature config trains a 4-channel encoder; see
                                  tools/check_transfer.py). In a CombinedDataset source it names that source's
                                  columns, which must hold every shared feature.
    SUFFIXES: ['.bin', '.npy']    FolderDataset: the file endings read (searched recursively)

Data (DATA_CONFIG, every dataset):
    MAX_BAD_SAMPLE_FRACTION: 0.1  training stops when more than this fraction of the samples read were bad
                                  (unreadable, wrong shape, no points in range; each is replaced and counted)
    SEED: 0                       base seed of the per-sample random streams when the dataset is built outside
                                  tools/train.py (which sets it from --seed)
    DROP_REPEATED_SWEEPS: False   NuScenesDataset: drop the repeated sweeps of a scene's first frames
    VERSION: v1.0-trainval        NuScenesDataset (OpenPCDet's key): the folder under DATA_PATH holding the infos
    FOV_POINTS_ONLY: True         KittiDataset (OpenPCDet's key): keep the points inside camera 2's image
    IMAGE_SHAPE: [375, 1242]      KittiDataset: (height, width) of camera 2's image for frames without image_2/<id>.png
                                  or an info giving it
    READ_LABELS: False            KittiDataset: each info gets `annos` (name, gt_boxes_lidar, num_points_in_gt) from
                                  label_2 + calib; reads every scan once at the start (the probe's labels)
    SOURCES[i].WEIGHT: 1.0        CombinedDataset: a source's share of each epoch, relative to the others

Fine-tuning (the detector config's MODEL):
    PRETRAINED_STRICT: True       fail when an encoder weight would keep its initial value; False loads what fits

MODEL (NAME: BEVMAE):
    VFE.NAME: PointTokenVFE       MeanVFE features; masked voxels get the learnable token
    VFE.POINT_TOKEN: True         False drops masked voxels from the encoder input instead
    VFE.TOKEN_DIM                 optional; if given it must equal the number of point features
    BACKBONE_3D.NAME              VoxelResBackBone8x | VoxelBackBone8x (stock, untouched); USE_BIAS as in OpenPCDet
    MAP_TO_BEV.NAME: HeightCompression, NUM_BEV_FEATURES: 256
    DECODER.NAME: BEVMAEDecoder
    DECODER.TYPE: conv3x3         conv3x3 (3x3 conv + BN + ReLU) | resblock (two 3x3 convs + BN, residual) |
                                  transformer (windowed multi-head self-attention + MLP)
    DECODER.NUM_PRED_POINTS: 20   points predicted per masked cell
    DECODER.SPARSE: auto          conv3x3: compute the conv and its BatchNorm on the cells next to non-empty cells
                                  only (same values, statistics and gradients as the dense conv, less work):
                                  True | False | auto (sparse on CPU, where it measures faster; dense on CUDA
                                  until benchmarks/gpu.sh has measured both); other decoder types: dense
    DECODER.WINDOW_SIZE: 8        transformer: cells per side of an attention window
    DECODER.NUM_HEADS: 8          transformer: attention heads; must divide NUM_BEV_FEATURES
    DECODER.MLP_RATIO: 4.0        transformer: MLP hidden width / NUM_BEV_FEATURES
    LOSS.W_COORD: 1.0, LOSS.W_DENSITY: 0.0   weights of the Chamfer and density terms; 0 switches a term off
                                  (its head is not built, its loss not computed); not both 0

OPTIMIZATION (besides OpenPCDet's keys):
    USE_AMP: False                mixed precision, as --use_amp
    AMP_DTYPE: auto               auto (fp16 + GradScaler on CUDA, bf16 on CPU) | float16 (+ GradScaler) | bfloat16
    LOSS_SCALE_FP16: 65536.0      initial GradScaler scale (fp16 only)
    BEV_PICTURE_INTERVAL: 200     every this many iterations rank 0 writes to TensorBoard (train/bev_picture) the
                                  BEV picture of the batch's first sample that tools/visualize.py draws: visible
                                  points, masked cells, true and predicted points of the masked cells; 0: none.
                                  Needs matplotlib (the viz extra); without it training goes on, with one warning
                                  (`--set` takes these four in any config, although none writes them)

The voxel-masking baseline (MODEL.NAME: VoxelMAE, the paper's masking-strategy table) replaces the masking step by
    NAME: voxel_mae_masking
    MASK_RATIO: 0.7               fraction of each sample's non-empty fine voxels that is masked (removed), in (0, 1)
    COORD_TARGET: normalized      offsets to the voxel centre divided per axis by: normalized (voxel_x, voxel_y,
                                  voxel_z) | isotropic (voxel_x on every axis) | absolute (1: metres)
and uses
    VFE.NAME: MeanVFE             (or PointTokenVFE with POINT_TOKEN: False; there is no token)
    DECODER.NAME: VoxelMAEDecoder, DECODER.TYPE: sparse_inverse, DECODER.NUM_PRED_POINTS: 5 per masked voxel
    LOSS.W_COORD: 1.0, LOSS.W_DENSITY: 0  (Chamfer only; there is no density target)
    MAP_TO_BEV                    not used (no BEV map is built); it may stay in the config
"""
ENCODER_STRIDES = {"VoxelBackBone8x": 8, "VoxelResBackBone8x": 8}
VFE_NAMES = ("MeanVFE", "PointTokenVFE")
DECODER_TYPES = ("conv3x3", "resblock", "transformer")
COORD_TARGETS = ("normalized", "isotropic", "absolute")
DENSITY_TARGETS = ("occupied_volume", "official", "num_points")
MASKING_STEPS = {"BEVMAE": "bev_mae_masking", "VoxelMAE": "voxel_mae_masking"}

MASKING_DEFAULTS = {"MASK_RATIO": 0.7, "BEV_STRIDE": 8, "COORD_TARGET": "isotropic",
                    "DENSITY_TARGET": "occupied_volume"}
MASKING_KEYS = set(MASKING_DEFAULTS) | {"NAME", "CELL_SIZE"}
VFE_DEFAULTS = {"POINT_TOKEN": True}
VFE_KEYS = set(VFE_DEFAULTS) | {"NAME", "TOKEN_DIM"}
DECODER_DEFAULTS = {"NAME": "BEVMAEDecoder", "TYPE": "conv3x3", "NUM_PRED_POINTS": 20, "SPARSE": "auto"}
DECODER_KEYS = set(DECODER_DEFAULTS) | {"WINDOW_SIZE", "NUM_HEADS", "MLP_RATIO"}
TRANSFORMER_DEFAULTS = {"WINDOW_SIZE": 8, "NUM_HEADS": 8, "MLP_RATIO": 4.0}
VOXEL_MASKING_DEFAULTS = {"MASK_RATIO": 0.7, "COORD_TARGET": "normalized"}
VOXEL_MASKING_KEYS = set(VOXEL_MASKING_DEFAULTS) | {"NAME"}
VOXEL_DECODER_DEFAULTS = {"NAME": "VoxelMAEDecoder", "TYPE": "sparse_inverse", "NUM_PRED_POINTS": 5}
LOSS_DEFAULTS = {"W_COORD": 1.0, "W_DENSITY": 0.0}
MAP_TO_BEV_DEFAULTS = {"NAME": "HeightCompression", "NUM_BEV_FEATURES": 256}
AMP_DEFAULTS = {"USE_AMP": False, "AMP_DTYPE": "auto", "LOSS_SCALE_FP16": 2.0 ** 16}
AMP_DTYPE_NAMES = ("auto", "float16", "bfloat16")
PICTURE_DEFAULTS = {"BEV_PICTURE_INTERVAL": 200}

FOLDER_DEFAULTS = {"COLUMNS": None, "SUFFIXES": [".bin", ".npy"]}
DATA_DEFAULTS = {"MAX_BAD_SAMPLE_FRACTION": 0.1, "SEED": 0, "DROP_REPEATED_SWEEPS": False}
NUSCENES_DEFAULTS = {"VERSION": "v1.0-trainval"}
KITTI_DEFAULTS = {"FOV_POINTS_ONLY": True, "IMAGE_SHAPE": [375, 1242], "READ_LABELS": False}
SOURCE_DEFAULTS = {"WEIGHT": 1.0}
DETECTOR_DEFAULTS = {"PRETRAINED_STRICT": True}
COLUMNS_DATASETS = ("FolderDataset",)
# Keys that `--set` may give although the config does not write them (the value replaces the default).
OPTIONAL_KEYS = {"DATA_CONFIG.COLUMNS": FOLDER_DEFAULTS["COLUMNS"],
                 **{f"OPTIMIZATION.{key}": value for key, value in {**AMP_DEFAULTS, **PICTURE_DEFAULTS}.items()}}
