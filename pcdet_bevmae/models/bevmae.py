"""The BEVMAE pre-training network: stock VFE / encoder / HeightCompression, then the BEV-MAE decoder."""
import torch
import torch.nn as nn

from ..backends import spconv_cpu
from ..backends.dist import all_reduce_sum_, world_size
from ..schema import resolve
from .losses import density_loss, masked_chamfer, parameters_zero


class BEVMAE(nn.Module):
    """OpenPCDet-style detector: modules built in `module_topology` order, one batch_dict through them.

    `registry` maps each topology name to a {NAME: class} dict; the OpenPCDet bridge swaps in OpenPCDet's
    own VFE / encoder / map-to-BEV registries, so the same network is built from OpenPCDet's classes.
    """

    module_topology = ["vfe", "backbone_3d", "map_to_bev_module", "bevmae_decoder"]
    cfg_keys = {"vfe": "VFE", "backbone_3d": "BACKBONE_3D", "map_to_bev_module": "MAP_TO_BEV",
                "bevmae_decoder": "DECODER"}
    registry = None  # set in models/__init__.py

    def __init__(self, model_cfg, num_class, dataset):
        super().__init__()
        self.model_cfg = model_cfg
        self.num_class = num_class
        self.dataset = dataset
        self.class_names = getattr(dataset, "class_names", None)
        self.register_buffer("global_step", torch.LongTensor(1).zero_())
        loss_cfg = resolve("loss", model_cfg.get("LOSS", {}))
        self.w_coord, self.w_density = float(loss_cfg["W_COORD"]), float(loss_cfg["W_DENSITY"])
        self.module_list = self.build_networks()

    def update_global_step(self):
        self.global_step += 1

    def build_networks(self):
        num_features = self.dataset.point_feature_encoder.num_point_features
        info = {
            "num_rawpoint_features": num_features,
            "num_point_features": num_features,
            "grid_size": self.dataset.grid_size,
            "point_cloud_range": self.dataset.point_cloud_range,
            "voxel_size": self.dataset.voxel_size,
        }
        module_list = []
        for name in self.module_topology:
            module = getattr(self, "build_" + name)(info)
            self.add_module(name, module)
            module_list.append(module)
        return module_list

    def _build(self, name, **kwargs):
        module_cfg = self.model_cfg[self.cfg_keys[name]]
        classes = self.registry[name]
        if module_cfg.NAME not in classes:
            raise KeyError(f"MODEL.{self.cfg_keys[name]}.NAME = {module_cfg.NAME!r}: known {sorted(classes)}")
        return classes[module_cfg.NAME](model_cfg=module_cfg, **kwargs)

    def build_vfe(self, info):
        vfe = self._build("vfe", num_point_features=info["num_rawpoint_features"],
                          point_cloud_range=info["point_cloud_range"], voxel_size=info["voxel_size"],
                          grid_size=info["grid_size"], depth_downsample_factor=None)
        info["num_point_features"] = vfe.get_output_feature_dim()
        return vfe

    def build_backbone_3d(self, info):
        encoder = self._build("backbone_3d", input_channels=info["num_point_features"],
                              grid_size=info["grid_size"], voxel_size=info["voxel_size"],
                              point_cloud_range=info["point_cloud_range"])
        info["num_point_features"] = encoder.num_point_features
        return encoder

    def build_map_to_bev_module(self, info):
        module = self._build("map_to_bev_module", grid_size=info["grid_size"])
        info["num_bev_features"] = module.num_bev_features
        return module

    def build_bevmae_decoder(self, info):
        # A term whose weight is 0 is switched off: its head is not built and its loss not computed.
        return self._build("bevmae_decoder", input_channels=info["num_bev_features"],
                           predict_coords=self.w_coord > 0, predict_density=self.w_density > 0)

    def forward(self, batch_dict):
        spconv_cpu.apply_for(batch_dict["voxels"])  # OpenPCDet's encoder classes, through the bridge
        # A decoder that reads the encoder's sparse output itself (DECODER.SPARSE) needs no dense BEV map.
        skip_bev = self.bevmae_decoder.reads_encoded_tensor(batch_dict["voxels"].device)
        for module in self.module_list:
            if skip_bev and module is self.map_to_bev_module:
                continue
            batch_dict = module(batch_dict)
        if self.training:
            loss, tb_dict, disp_dict = self.get_training_loss(batch_dict)
            return {"loss": loss}, tb_dict, disp_dict
        pred_dicts = {key: batch_dict[key] for key in
                      ("bevmae_pred_points", "bevmae_pred_density", "bev_mask_cells") if key in batch_dict}
        return pred_dicts, {}

    @staticmethod
    def _cross_rank_scale(num_cells, device):
        """Factor turning this rank's per-cell mean into its share of the mean over all ranks' cells, so that
        DDP's gradient averaging gives the same step as one process with the whole batch."""
        if world_size() == 1:
            return 1.0
        total = all_reduce_sum_(torch.tensor([float(num_cells)], device=device))
        return num_cells * world_size() / max(total.item(), 1.0)

    def get_training_loss(self, batch_dict):
        # one row per masked cell in whichever head is on
        pred = batch_dict["bevmae_pred_points" if self.w_coord > 0 else "bevmae_pred_density"]
        num_cells = int(pred.shape[0])
        scale = self._cross_rank_scale(num_cells, pred.device)
        tb_dict = {"num_masked_cells": float(num_cells),
                   "num_target_points": float(batch_dict["bev_mask_points"].shape[0])}
        if num_cells == 0:
            # Zero loss that still reaches every parameter, so gradients (and DDP) stay defined.
            zero = batch_dict["bevmae_zero"] + parameters_zero(self)
            tb_dict.update(loss_coord=0.0, loss_density=0.0)
            return zero, tb_dict, {}
        loss = batch_dict["bevmae_zero"]
        loss_coord = loss_density = 0.0
        if self.w_coord > 0:
            loss_coord = masked_chamfer(batch_dict["bevmae_pred_points"], batch_dict["bev_mask_points"],
                                        batch_dict["bev_mask_point_cell"])
            loss = loss + scale * self.w_coord * loss_coord
            loss_coord = loss_coord.item()
        if self.w_density > 0:
            loss_density = density_loss(batch_dict["bevmae_pred_density"], batch_dict["bev_mask_density"])
            loss = loss + scale * self.w_density * loss_density
            loss_density = loss_density.item()
        tb_dict.update(loss_coord=loss_coord, loss_density=loss_density)
        return loss, tb_dict, {}
