# BEV-MAE pre-training of the encoder of OpenPCDet's waymo_models/centerpoint_without_resnet.yaml
# (VoxelBackBone8x); everything else as bevmae_pretrain.yaml.
_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain.yaml

MODEL:
    BACKBONE_3D:
        NAME: VoxelBackBone8x
