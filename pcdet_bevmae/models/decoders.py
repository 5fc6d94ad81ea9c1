"""The BEV decoder and the per-cell prediction heads."""
import torch.nn as nn


class BEVMAEDecoder(nn.Module):
    """BEV map → decoder → features gathered at the masked cells → L points and one density per cell.

    The heads are linear layers applied to the gathered cells only (equal to 1x1 convs, but cheaper).
    """

    def __init__(self, model_cfg, input_channels, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg
        self.num_pred_points = model_cfg.get("NUM_PRED_POINTS", 20)
        decoder_type = model_cfg.get("TYPE", "conv3x3")
        if decoder_type != "conv3x3":
            raise ValueError(f"MODEL.DECODER.TYPE {decoder_type!r} is not available; use conv3x3")
        self.blocks = nn.Sequential(
            nn.Conv2d(input_channels, input_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(input_channels),
            nn.ReLU(),
        )
        self.coord_head = nn.Linear(input_channels, 3 * self.num_pred_points)
        self.density_head = nn.Linear(input_channels, 1)

    def forward(self, batch_dict):
        bev = self.blocks(batch_dict["spatial_features"])
        cells = batch_dict["bev_mask_cells"].long()  # (b, cell_y, cell_x)
        feats = bev[cells[:, 0], :, cells[:, 1], cells[:, 2]]
        batch_dict["bevmae_pred_points"] = self.coord_head(feats).view(-1, self.num_pred_points, 3)
        batch_dict["bevmae_pred_density"] = self.density_head(feats).squeeze(1)
        # Keeps every decoder parameter in the graph when a batch has no masked cell.
        batch_dict["bevmae_zero"] = bev.sum() * 0.0
        return batch_dict
