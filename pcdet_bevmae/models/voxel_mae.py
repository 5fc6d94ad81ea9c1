"""The voxel-masking baseline of the paper's masking-strategy table: `MODEL.NAME: VoxelMAE`.

Masked voxels leave the input (the `voxel_mae_masking` step), the stock VFE and encoder run on the visible
voxels, and a sparse decoder goes back to input resolution to predict the points of each masked voxel, scored
with the same `masked_chamfer` as BEV-MAE.

The decoder (`VoxelMAEDecoder`, DECODER.TYPE `sparse_inverse`), UNet style (as OpenPCDet's UNetV2 decoder):

    encoded (conv_out) --inverse 'spconv_down2'--> x_conv4 sites, fused with x_conv4
                       --inverse 'spconv4'------> x_conv3 sites, fused with x_conv3
                       --inverse 'spconv3'------> x_conv2 sites, fused with x_conv2        D2
                       --inverse 'spconv2'------> x_conv1 sites (the visible voxels), fused with x_conv1   D1
    D2 --inverse onto the masked voxels--> M features;  [D1 ; M] --SubM 3x3x3 on visible + masked--> heads

Each inverse conv uses the indice pairs of the encoder's own strided conv of that key, so it lands exactly on
that conv's input sites; each fusion concatenates the encoder's features there and applies a 3x3x3 SubM conv
that reuses the encoder's submanifold pairs of those sites.

The masked voxels are not encoder sites, so no encoder key reaches them. Two steps give them features:
1. Onto the masked sites: a strided conv with the geometry of the encoder's `spconv2` (kernel 3, stride 2,
   padding 1) is run on the masked sites alone, only to build their pairs to stride-2 sites M2 (its values are
   discarded; its weight is a fixed non-persistent buffer). D2 is copied onto M2 (zero where an M2 site is not an
   x_conv2 site) and the inverse of that conv maps M2 back onto the masked voxels. A masked voxel thus sees D2 at
   every stride-2 site whose 3x3x3 window holds it, i.e. the visible voxels within about 3 fine voxels through
   features that carry the encoder's whole receptive field. (The output of an inverse conv at a fine site
   depends only on the coarse sites covering it, so running it on the masked sites alone gives the same rows
   as running it on the union of visible and masked sites.)
2. At input resolution: one 3x3x3 SubM conv over the union of the visible sites (features D1) and the masked
   sites (features from step 1), so each masked voxel also reads the full-resolution decoded features of its
   visible neighbours. Its rows at the masked sites feed the point head; the visible rows are not scored.
A masked voxel with no visible voxel within reach of either step gets only the biases of the layers after them;
the loss still counts it.
"""
import spconv.pytorch as spconv
import torch
import torch.nn as nn

from ..backends import spconv_cpu
from ..schema import resolve
from .bevmae import BEVMAE
from .encoders import BN_EPS, BN_MOMENTUM
from .losses import masked_chamfer, parameters_zero


def _bn(channels):
    return nn.BatchNorm1d(channels, eps=BN_EPS, momentum=BN_MOMENTUM)


def _find_subm_key(tensor):
    """An encoder submanifold indice key whose sites are exactly `tensor`'s, or None."""
    for key, data in tensor.indice_dict.items():
        if getattr(data, "is_subm", False) and list(data.spatial_shape) == list(tensor.spatial_shape) \
                and data.indices.shape[0] == tensor.indices.shape[0] and torch.equal(data.indices, tensor.indices):
            return key
    return None


class _UpBlock(nn.Module):
    """Inverse conv (encoder key) + BN + ReLU, then concat with the encoder's features of those sites and a
    3x3x3 SubM conv + BN + ReLU."""

    def __init__(self, in_channels, out_channels, kernel_size, indice_key, fuse_key):
        super().__init__()
        self.up = spconv.SparseInverseConv3d(in_channels, out_channels, kernel_size, indice_key=indice_key,
                                             bias=False)
        self.up_bn = _bn(out_channels)
        self.fuse = spconv.SubMConv3d(2 * out_channels, out_channels, 3, padding=1, bias=False, indice_key=fuse_key)
        self.fuse_bn = _bn(out_channels)
        self.fuse_key = fuse_key

    def forward(self, x, lateral):
        x = self.up(x)
        x = x.replace_feature(torch.relu(self.up_bn(x.features)))
        if not torch.equal(x.indices, lateral.indices):
            raise RuntimeError("VoxelMAEDecoder: an inverse conv did not land on the encoder's sites")
        reuse = _find_subm_key(lateral)
        if reuse is not None:  # the encoder's own submanifold pairs of these sites
            self.fuse.indice_key = reuse
        x = x.replace_feature(torch.cat([x.features, lateral.features], dim=1))
        x = self.fuse(x)
        return x.replace_feature(torch.relu(self.fuse_bn(x.features)))


class VoxelMAEDecoder(nn.Module):
    """Sparse inverse-conv decoder back to input resolution; L points per masked voxel (see the module doc)."""

    MASK_KEY = "voxelmae_masked_down"
    UNION_KEY = "voxelmae_union"

    def __init__(self, model_cfg, backbone_channels, num_encoded_features, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg
        self.num_pred_points = int(resolve("voxel_decoder", model_cfg).NUM_PRED_POINTS)
        c1, c2, c3, c4 = (backbone_channels[k] for k in ("x_conv1", "x_conv2", "x_conv3", "x_conv4"))
        self.up_out = _UpBlock(num_encoded_features, c4, (3, 1, 1), "spconv_down2", "voxelmae_subm4")
        self.up4 = _UpBlock(c4, c3, 3, "spconv4", "voxelmae_subm3")
        self.up3 = _UpBlock(c3, c2, 3, "spconv3", "voxelmae_subm2")
        self.up2 = _UpBlock(c2, c1, 3, "spconv2", "voxelmae_subm1")
        self.index_conv = spconv.SparseConv3d(1, 1, 3, stride=2, padding=1, bias=False, indice_key=self.MASK_KEY)
        layout = self.index_conv.weight.detach()
        del self.index_conv.weight  # only its indice pairs are used: a fixed buffer, not a parameter
        self.index_conv.register_buffer("weight", torch.zeros_like(layout), persistent=False)
        self.to_masked = spconv.SparseInverseConv3d(c2, c1, 3, indice_key=self.MASK_KEY, bias=False)
        self.masked_bn = _bn(c1)
        self.union_conv = spconv.SubMConv3d(c1, c1, 3, padding=1, bias=False, indice_key=self.UNION_KEY)
        self.union_bn = _bn(c1)
        self.coord_head = nn.Linear(c1, 3 * self.num_pred_points)

    @staticmethod
    def _linear(indices, shape):
        idx = indices.long()
        return ((idx[:, 0] * shape[0] + idx[:, 1]) * shape[1] + idx[:, 2]) * shape[2] + idx[:, 3]

    def masked_features(self, d2, masked, fine_shape, batch_size):
        """Step 1: features [M, C1] at the masked voxels `masked` [M, 4] (b, z, y, x) from D2 on the x_conv2
        sites."""
        probe = spconv.SparseConvTensor(masked.new_zeros((masked.shape[0], 1), dtype=d2.features.dtype),
                                        masked.int(), list(fine_shape), batch_size)
        m2 = self.index_conv(probe)                 # stride-2 sites covering the masked voxels, and their pairs
        if list(m2.spatial_shape) != list(d2.spatial_shape):
            raise RuntimeError(f"VoxelMAEDecoder: masked stride-2 grid {m2.spatial_shape} differs from the "
                               f"encoder's x_conv2 grid {d2.spatial_shape}")
        shape = list(d2.spatial_shape)
        d2_keys = self._linear(d2.indices, shape)
        order = torch.argsort(d2_keys)
        sorted_keys = d2_keys[order]
        m2_keys = self._linear(m2.indices, shape)
        slot = torch.searchsorted(sorted_keys, m2_keys).clamp_max(max(sorted_keys.numel() - 1, 0))
        found = sorted_keys[slot] == m2_keys
        rows = torch.where(found, order[slot], torch.full_like(slot, d2.features.shape[0]))
        padded = torch.cat([d2.features, d2.features.new_zeros(1, d2.features.shape[1])])
        m2 = m2.replace_feature(padded[rows])
        out = self.to_masked(m2)                    # rows in the order of `masked`
        return torch.relu(self.masked_bn(out.features))

    def union_features(self, d1, masked, masked_feats):
        """Step 2: one SubM conv over the visible sites (D1) and the masked sites; the masked rows [M, C1]."""
        union = spconv.SparseConvTensor(torch.cat([d1.features, masked_feats]),
                                        torch.cat([d1.indices, masked.int()]), d1.spatial_shape, d1.batch_size)
        out = self.union_conv(union)
        return torch.relu(self.union_bn(out.features[d1.features.shape[0]:]))

    def forward(self, batch_dict):
        encoded = batch_dict["encoded_spconv_tensor"]
        feats = batch_dict["multi_scale_3d_features"]
        x = self.up_out(encoded, feats["x_conv4"])
        x = self.up4(x, feats["x_conv3"])
        d2 = self.up3(x, feats["x_conv2"])
        d1 = self.up2(d2, feats["x_conv1"])
        masked = batch_dict["voxel_mask_coords"]
        if masked.shape[0] > 0:
            out = self.masked_features(d2, masked, d1.spatial_shape, batch_dict["batch_size"])
            out = self.union_features(d1, masked, out)
            batch_dict["voxelmae_pred_points"] = self.coord_head(out).view(-1, self.num_pred_points, 3)
        else:
            batch_dict["voxelmae_pred_points"] = d1.features.new_zeros((0, self.num_pred_points, 3))
        batch_dict["voxelmae_zero"] = parameters_zero(self)   # for a batch without masked voxels
        return batch_dict


class VoxelMAE(BEVMAE):
    """VFE → encoder (visible voxels) → VoxelMAEDecoder; loss W_COORD * masked Chamfer at the masked voxels."""

    module_topology = ["vfe", "backbone_3d", "voxelmae_decoder"]
    cfg_keys = {"vfe": "VFE", "backbone_3d": "BACKBONE_3D", "voxelmae_decoder": "DECODER"}
    registry = None  # set in models/__init__.py

    def build_backbone_3d(self, info):
        encoder = super().build_backbone_3d(info)
        info["backbone_channels"] = encoder.backbone_channels
        return encoder

    def build_voxelmae_decoder(self, info):
        return self._build("voxelmae_decoder", backbone_channels=info["backbone_channels"],
                           num_encoded_features=info["num_point_features"])

    def forward(self, batch_dict):
        spconv_cpu.apply_for(batch_dict["voxels"])
        for module in self.module_list:
            batch_dict = module(batch_dict)
        if self.training:
            loss, tb_dict, disp_dict = self.get_training_loss(batch_dict)
            return {"loss": loss}, tb_dict, disp_dict
        return {key: batch_dict[key] for key in ("voxelmae_pred_points", "voxel_mask_coords")}, {}

    def get_training_loss(self, batch_dict):
        pred = batch_dict["voxelmae_pred_points"]
        num_voxels = int(pred.shape[0])
        scale = self._cross_rank_scale(num_voxels, pred.device)
        tb_dict = {"num_masked_voxels": float(num_voxels),
                   "num_target_points": float(batch_dict["voxel_mask_points"].shape[0])}
        if num_voxels == 0:
            zero = batch_dict["voxelmae_zero"] + parameters_zero(self)
            tb_dict.update(loss_coord=0.0)
            return zero, tb_dict, {}
        loss_coord = masked_chamfer(pred, batch_dict["voxel_mask_points"], batch_dict["voxel_mask_point_voxel"])
        tb_dict.update(loss_coord=loss_coord.item())
        return scale * self.w_coord * loss_coord + batch_dict["voxelmae_zero"], tb_dict, {}
