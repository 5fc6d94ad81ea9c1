"""The two stock OpenPCDet sparse encoders, layer for layer.

Module names, weight shapes (spconv 2.x KRSC), BatchNorm settings and the batch_dict contract are those of
OpenPCDet's VoxelBackBone8x and VoxelResBackBone8x, so their state_dict loads into stock detectors unchanged.
Nothing BEV-MAE-specific lives here: masking happens before the encoder, decoding after it.
"""
from functools import partial

import spconv.pytorch as spconv
import torch.nn as nn

from ..backends import spconv_cpu


# OpenPCDet's encoder BatchNorm; the VoxelMAE decoder's layers use the same.
BN_EPS, BN_MOMENTUM = 1e-3, 0.01
FIRST_LAYER_CHANNELS = 16  # conv_input's output width in both stock encoders


def _norm_fn():
    return partial(nn.BatchNorm1d, eps=BN_EPS, momentum=BN_MOMENTUM)


def conv_bn_relu(in_channels, out_channels, kernel_size, indice_key, stride=1, padding=0, conv_type="subm",
                 norm_fn=None):
    if conv_type == "subm":
        conv = spconv.SubMConv3d(in_channels, out_channels, kernel_size, bias=False, indice_key=indice_key)
    elif conv_type == "spconv":
        conv = spconv.SparseConv3d(in_channels, out_channels, kernel_size, stride=stride, padding=padding,
                                   bias=False, indice_key=indice_key)
    else:
        raise ValueError(f"unknown conv_type {conv_type!r}")
    return spconv.SparseSequential(conv, norm_fn(out_channels), nn.ReLU())


class SparseBasicBlock(spconv.SparseModule):
    """Two 3x3x3 submanifold convs with a residual connection."""

    def __init__(self, inplanes, planes, norm_fn, indice_key, bias=None):
        super().__init__()
        bias = norm_fn is not None if bias is None else bias
        self.conv1 = spconv.SubMConv3d(inplanes, planes, 3, stride=1, padding=1, bias=bias, indice_key=indice_key)
        self.bn1 = norm_fn(planes)
        self.relu = nn.ReLU()
        self.conv2 = spconv.SubMConv3d(planes, planes, 3, stride=1, padding=1, bias=bias, indice_key=indice_key)
        self.bn2 = norm_fn(planes)

    def forward(self, x):
        identity = x.features
        out = self.conv1(x)
        out = out.replace_feature(self.relu(self.bn1(out.features)))
        out = self.conv2(out)
        out = out.replace_feature(self.relu(self.bn2(out.features) + identity))
        return out


class _Encoder8x(nn.Module):
    stage_channels = None  # (conv1, conv2, conv3, conv4) output widths

    def __init__(self, model_cfg, input_channels, grid_size, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg
        self.sparse_shape = grid_size[::-1] + [1, 0, 0]
        self.conv_input = spconv.SparseSequential(
            spconv.SubMConv3d(input_channels, FIRST_LAYER_CHANNELS, 3, padding=1, bias=False, indice_key="subm1"),
            _norm_fn()(FIRST_LAYER_CHANNELS),
            nn.ReLU(),
        )
        last_pad = model_cfg.get("last_pad", 0)
        self.conv_out = spconv.SparseSequential(
            spconv.SparseConv3d(self.stage_channels[3], 128, (3, 1, 1), stride=(2, 1, 1), padding=last_pad,
                                bias=False, indice_key="spconv_down2"),
            _norm_fn()(128),
            nn.ReLU(),
        )
        self.num_point_features = 128
        self.backbone_channels = dict(zip(("x_conv1", "x_conv2", "x_conv3", "x_conv4"), self.stage_channels))

    def forward(self, batch_dict):
        spconv_cpu.apply_for(batch_dict["voxel_features"])
        input_sp_tensor = spconv.SparseConvTensor(
            features=batch_dict["voxel_features"],
            indices=batch_dict["voxel_coords"].int(),
            spatial_shape=self.sparse_shape,
            batch_size=batch_dict["batch_size"],
        )
        x = self.conv_input(input_sp_tensor)
        x_conv1 = self.conv1(x)
        x_conv2 = self.conv2(x_conv1)
        x_conv3 = self.conv3(x_conv2)
        x_conv4 = self.conv4(x_conv3)
        out = self.conv_out(x_conv4)
        batch_dict.update({
            "encoded_spconv_tensor": out,
            "encoded_spconv_tensor_stride": 8,
            "multi_scale_3d_features": {"x_conv1": x_conv1, "x_conv2": x_conv2, "x_conv3": x_conv3,
                                        "x_conv4": x_conv4},
            "multi_scale_3d_strides": {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8},
        })
        return batch_dict


class VoxelBackBone8x(_Encoder8x):
    stage_channels = (16, 32, 64, 64)

    def __init__(self, model_cfg, input_channels, grid_size, **kwargs):
        super().__init__(model_cfg, input_channels, grid_size, **kwargs)
        block = partial(conv_bn_relu, norm_fn=_norm_fn())
        self.conv1 = spconv.SparseSequential(block(16, 16, 3, padding=1, indice_key="subm1"))
        self.conv2 = spconv.SparseSequential(
            block(16, 32, 3, stride=2, padding=1, indice_key="spconv2", conv_type="spconv"),
            block(32, 32, 3, padding=1, indice_key="subm2"),
            block(32, 32, 3, padding=1, indice_key="subm2"),
        )
        self.conv3 = spconv.SparseSequential(
            block(32, 64, 3, stride=2, padding=1, indice_key="spconv3", conv_type="spconv"),
            block(64, 64, 3, padding=1, indice_key="subm3"),
            block(64, 64, 3, padding=1, indice_key="subm3"),
        )
        self.conv4 = spconv.SparseSequential(
            block(64, 64, 3, stride=2, padding=(0, 1, 1), indice_key="spconv4", conv_type="spconv"),
            block(64, 64, 3, padding=1, indice_key="subm4"),
            block(64, 64, 3, padding=1, indice_key="subm4"),
        )


class VoxelResBackBone8x(_Encoder8x):
    stage_channels = (16, 32, 64, 128)

    def __init__(self, model_cfg, input_channels, grid_size, **kwargs):
        super().__init__(model_cfg, input_channels, grid_size, **kwargs)
        norm_fn = _norm_fn()
        use_bias = model_cfg.get("USE_BIAS", None)
        block = partial(conv_bn_relu, norm_fn=norm_fn)
        res = partial(SparseBasicBlock, norm_fn=norm_fn, bias=use_bias)
        self.conv1 = spconv.SparseSequential(res(16, 16, indice_key="res1"), res(16, 16, indice_key="res1"))
        self.conv2 = spconv.SparseSequential(
            block(16, 32, 3, stride=2, padding=1, indice_key="spconv2", conv_type="spconv"),
            res(32, 32, indice_key="res2"), res(32, 32, indice_key="res2"),
        )
        self.conv3 = spconv.SparseSequential(
            block(32, 64, 3, stride=2, padding=1, indice_key="spconv3", conv_type="spconv"),
            res(64, 64, indice_key="res3"), res(64, 64, indice_key="res3"),
        )
        self.conv4 = spconv.SparseSequential(
            block(64, 128, 3, stride=2, padding=(0, 1, 1), indice_key="spconv4", conv_type="spconv"),
            res(128, 128, indice_key="res4"), res(128, 128, indice_key="res4"),
        )
