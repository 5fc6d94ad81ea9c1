"""Voxel feature encoders: OpenPCDet's MeanVFE, and MeanVFE with BEV-MAE's learnable point token."""
import torch
import torch.nn as nn

from ..schema import resolve


class MeanVFE(nn.Module):
    """Mean of the points of each voxel (all raw columns); no parameters."""

    def __init__(self, model_cfg, num_point_features, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg
        self.num_point_features = num_point_features

    def get_output_feature_dim(self):
        return self.num_point_features

    def forward(self, batch_dict, **kwargs):
        voxels, num_points = batch_dict["voxels"], batch_dict["voxel_num_points"]
        normalizer = torch.clamp_min(num_points.view(-1, 1).to(voxels.dtype), 1.0)
        batch_dict["voxel_features"] = voxels.sum(dim=1) / normalizer
        return batch_dict


class PointToken(nn.Module):
    """The shared learnable token. A leaf module, so optimizers that gather leaf-module parameters
    (OpenPCDet's adam_onecycle) train it."""

    def __init__(self, dim):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(dim))

    def forward(self, count):
        return self.weight.unsqueeze(0).expand(count, -1)


class PointTokenVFE(MeanVFE):
    """MeanVFE, then the features of masked voxels (`voxel_masked`) are replaced by the point token, keeping
    their coordinates; with POINT_TOKEN: False the masked voxels are removed from the input instead."""

    def __init__(self, model_cfg, num_point_features, **kwargs):
        super().__init__(model_cfg, num_point_features, **kwargs)
        self.use_token = resolve("vfe", model_cfg).POINT_TOKEN
        if self.use_token:
            self.bevmae_token = PointToken(num_point_features)

    def forward(self, batch_dict, **kwargs):
        batch_dict = super().forward(batch_dict)
        if "voxel_masked" not in batch_dict:
            return batch_dict
        masked = batch_dict["voxel_masked"].bool()
        features = batch_dict["voxel_features"]
        if self.use_token:
            token = self.bevmae_token(features.shape[0]).to(features.dtype)
            batch_dict["voxel_features"] = torch.where(masked.unsqueeze(1), token, features)
        else:
            keep = ~masked
            batch_dict["voxel_features"] = features[keep]
            batch_dict["voxel_coords"] = batch_dict["voxel_coords"][keep]
        return batch_dict
