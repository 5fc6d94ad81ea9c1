"""OpenPCDet's HeightCompression: the encoder's sparse output densified and its height folded into channels."""
import torch.nn as nn


class HeightCompression(nn.Module):
    def __init__(self, model_cfg, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg
        self.num_bev_features = model_cfg.NUM_BEV_FEATURES

    def forward(self, batch_dict):
        encoded = batch_dict["encoded_spconv_tensor"]
        spatial_features = encoded.dense()
        n, c, d, h, w = spatial_features.shape
        batch_dict["spatial_features"] = spatial_features.view(n, c * d, h, w)
        batch_dict["spatial_features_stride"] = batch_dict["encoded_spconv_tensor_stride"]
        return batch_dict
