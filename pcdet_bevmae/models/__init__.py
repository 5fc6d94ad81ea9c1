"""Model registries (plain dicts, as in OpenPCDet) and `build_network`."""
from .bevmae import BEVMAE
from .decoders import BEVMAEDecoder
from .encoders import VoxelBackBone8x, VoxelResBackBone8x
from .map_to_bev import HeightCompression
from .vfe import MeanVFE, PointTokenVFE
from .voxel_mae import VoxelMAE, VoxelMAEDecoder

VFES = {"MeanVFE": MeanVFE, "PointTokenVFE": PointTokenVFE}
BACKBONES_3D = {"VoxelBackBone8x": VoxelBackBone8x, "VoxelResBackBone8x": VoxelResBackBone8x}
MAP_TO_BEV = {"HeightCompression": HeightCompression}
DECODERS = {"BEVMAEDecoder": BEVMAEDecoder}
VOXEL_DECODERS = {"VoxelMAEDecoder": VoxelMAEDecoder}
DETECTORS = {"BEVMAE": BEVMAE, "VoxelMAE": VoxelMAE}

BEVMAE.registry = {"vfe": VFES, "backbone_3d": BACKBONES_3D, "map_to_bev_module": MAP_TO_BEV,
                   "bevmae_decoder": DECODERS}
VoxelMAE.registry = {"vfe": VFES, "backbone_3d": BACKBONES_3D, "voxelmae_decoder": VOXEL_DECODERS}


def build_network(model_cfg, num_class, dataset):
    if model_cfg.NAME not in DETECTORS:
        raise KeyError(f"MODEL.NAME = {model_cfg.NAME!r}: pcdet_bevmae builds {sorted(DETECTORS)} on its own; "
                       "detector configs are trained through OpenPCDet")
    return DETECTORS[model_cfg.NAME](model_cfg=model_cfg, num_class=num_class, dataset=dataset)
