"""The BEV decoder and the per-cell prediction heads.

`MODEL.DECODER.TYPE` picks the block run on the BEV map (the paper's decoder table):

- `conv3x3` (default): one 3x3 conv (no bias) + BatchNorm + ReLU. With `SPARSE` the same conv and the same
  BatchNorm are computed only on the cells where the conv's output can be non-zero (`support_conv3x3`), from
  the encoder's sparse output directly (the dense BEV map is then not built); outputs, statistics and the
  gradients of the parameters and the encoder equal the dense version's. `SPARSE: auto` (the default) takes
  the sparse form where it measures faster: on CPU (`benchmarks/step_overhead.py`); on CUDA the dense conv
  (cuDNN) until `benchmarks/gpu.sh` has measured both.
- `resblock`: a ResNet basic block: conv3x3-BN-ReLU-conv3x3-BN, plus the input, then ReLU.
- `transformer`: one pre-norm transformer block (multi-head self-attention, then an MLP, each with a residual)
  over non-overlapping `WINDOW_SIZE` x `WINDOW_SIZE` windows of BEV cells, with a learnable position embedding
  per window position. A cell attends to the cells of its own window only; cells of the padding that completes
  the last row / column of windows are never attended to. Only the windows holding a masked cell are computed.

For conv3x3 and resblock `self.blocks(bev)` maps the whole [B, C, H, W] map to the decoded map; the transformer
decodes the windows it is given (`partition`, `forward_windows`). The heads are linear layers applied to the
masked cells only (equal to 1x1 convs, but cheaper). A head whose loss weight is 0 is not built, so nothing is
computed for it and no parameter goes unused.
"""
import spconv.pytorch as spconv
import torch
import torch.nn as nn
import torch.nn.functional as F

from ..backends import spconv_cpu
from ..schema import resolve
from .losses import parameters_zero
from .support_batchnorm import SupportBatchNorm
from .sync_bn import synchronizes


class ResBlock(nn.Module):
    """Two 3x3 convs with BatchNorm and an identity shortcut (He et al.'s basic block, same width)."""

    def __init__(self, channels):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)

    def forward(self, x):
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + x)


class WindowPositionEmbedding(nn.Module):
    """A learnable vector per position of a window. A leaf module, so optimizers that gather leaf-module
    parameters (OpenPCDet's adam_onecycle) train it."""

    def __init__(self, length, channels):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(length, channels))
        nn.init.trunc_normal_(self.weight, std=0.02)

    def forward(self, tokens):
        return tokens + self.weight


class WindowTransformerBlock(nn.Module):
    """Pre-norm transformer block over non-overlapping windows of a BEV map: `partition` cuts the map into
    windows, `forward_windows` decodes some of them (each window's output depends on that window's input only).
    """

    def __init__(self, channels, window_size=8, num_heads=8, mlp_ratio=4.0):
        super().__init__()
        self.channels, self.window_size, self.num_heads = channels, window_size, num_heads
        self.pos_embed = WindowPositionEmbedding(window_size * window_size, channels)
        self.norm1 = nn.LayerNorm(channels)
        self.qkv = nn.Linear(channels, 3 * channels)
        self.proj = nn.Linear(channels, channels)
        self.norm2 = nn.LayerNorm(channels)
        hidden = int(round(channels * mlp_ratio))
        self.mlp = nn.Sequential(nn.Linear(channels, hidden), nn.GELU(), nn.Linear(hidden, channels))

    def grid(self, height, width):
        ws = self.window_size
        return -(-height // ws), -(-width // ws)

    def partition(self, bev):
        """[B, C, H, W] → tokens [B * nH * nW, ws * ws, C] (window-major, row-major inside a window) and the
        validity [nH * nW, ws * ws] of each position (False on the padding)."""
        b, c, h, w = bev.shape
        ws = self.window_size
        n_h, n_w = self.grid(h, w)
        padded = F.pad(bev, (0, n_w * ws - w, 0, n_h * ws - h))
        tokens = padded.view(b, c, n_h, ws, n_w, ws).permute(0, 2, 4, 3, 5, 1).reshape(b * n_h * n_w, ws * ws, c)
        valid = torch.zeros(n_h * ws, n_w * ws, dtype=torch.bool, device=bev.device)
        valid[:h, :w] = True
        valid = valid.view(n_h, ws, n_w, ws).permute(0, 2, 1, 3).reshape(n_h * n_w, ws * ws)
        return tokens, valid

    def forward_windows(self, tokens, valid):
        """tokens [N, ws * ws, C], valid [N, ws * ws] → decoded tokens [N, ws * ws, C]."""
        n, length, c = tokens.shape
        heads = self.num_heads
        x = self.pos_embed(tokens)
        qkv = self.qkv(self.norm1(x)).view(n, length, 3, heads, c // heads).permute(2, 0, 3, 1, 4)
        mask = None if bool(valid.all()) else valid.view(n, 1, 1, length)
        attn = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=mask)
        x = x + self.proj(attn.transpose(1, 2).reshape(n, length, c))
        return x + self.mlp(self.norm2(x))


class _SupportConv(spconv.SparseConv2d):
    """spconv's 2-D sparse conv (3x3, stride 1, padding 1, no bias), whose output sites are exactly the occupied
    cells dilated by one, run with the weight of the dense decoder's nn.Conv2d (passed per call, so the module
    holds no parameter and the state_dict stays the dense one's)."""

    def __init__(self, channels):
        super().__init__(channels, channels, 3, padding=1, bias=False)
        del self.weight

    def forward(self, x, conv2d_weight):
        self.weight = conv2d_weight.permute(0, 2, 3, 1).contiguous()      # [Cout, Cin, 3, 3] -> spconv's KRSC
        try:
            return super().forward(x)
        finally:
            del self.weight


def occupied_rows(batch_dict):
    """The BEV map's occupied cells and their features, without densifying: (cells [K, 3] long (b, y, x) in
    ascending order, features [K, C], (B, C, H, W)).

    The occupied cells are those where the encoder output has a site (at any height), the only cells where the
    map can be non-zero. Read from `encoded_spconv_tensor` (channel c * D + d = channel c at height d, as
    HeightCompression folds it) when there is no `spatial_features`; otherwise gathered from that dense map
    (with the encoder's sites, if given, else the cells with a non-zero channel)."""
    encoded = batch_dict.get("encoded_spconv_tensor")
    bev = batch_dict.get("spatial_features")
    if bev is not None:
        b, c, h, w = bev.shape
    else:
        depth, h, w = (int(v) for v in encoded.spatial_shape)
        b, c = int(encoded.batch_size), encoded.features.shape[1] * depth
    if encoded is None:
        cells = torch.nonzero((bev != 0).any(dim=1))
        return cells, bev[cells[:, 0], :, cells[:, 1], cells[:, 2]], (b, c, h, w)
    idx = encoded.indices.long()
    site_cell = (idx[:, 0] * h + idx[:, 2]) * w + idx[:, 3]
    row = torch.full((b * h * w,), -1, dtype=torch.long, device=idx.device)
    row[site_cell] = 0
    flat = torch.nonzero(row >= 0).squeeze(1)
    row[flat] = torch.arange(flat.numel(), device=idx.device)
    cells = torch.stack([flat // (h * w), (flat // w) % h, flat % w], dim=1)
    if bev is not None:
        return cells, bev[cells[:, 0], :, cells[:, 1], cells[:, 2]], (b, c, h, w)
    channels = encoded.features.shape[1]
    feats = encoded.features.new_zeros(flat.numel(), channels, c // channels)
    feats[row[site_cell], :, idx[:, 1]] = encoded.features          # [K, C, D]: channel c * D + d once flat
    return cells, feats.view(flat.numel(), c), (b, c, h, w)


def support_conv3x3(block, sparse_conv, x_occ, occupied, shape, cells):
    """Conv2d 3x3 (padding 1, no bias) + BatchNorm2d + ReLU of `block` (the conv3x3 decoder's Sequential),
    evaluated on the support only, the conv by `sparse_conv` (a `_SupportConv`); returns the outputs [M, C] at
    `cells` [M, 3] (b, y, x). `occupied` [K, 3] (b, y, x) and `x_occ` [K, C]: the cells where the
    map [B, C, H, W] (`shape`) may be non-zero, and their features; the map itself is never built.

    Without a bias the conv is zero wherever its 3x3 neighbourhood of the input is zero. The BEV map is zero
    outside the occupied cells (the encoder output's sites), so the conv can be non-zero only on the occupied
    cells dilated by one (the support S). BatchNorm's training statistics over all N = B*H*W positions follow
    from the values on S and the count of zeros elsewhere (models/support_batchnorm.py, which also gives the
    analytic backward), and the running statistics are updated as BatchNorm2d does (unbiased variance, same
    momentum). Dense and support evaluation give the same outputs at every cell (a requested cell outside S has
    conv value 0, as in the dense map), the same statistics, and the same gradients for the parameters and for
    the map at every occupied cell (the 3x3 neighbourhood of an occupied cell lies in S). The map's gradient at
    empty cells is left 0 (the dense conv gives them one, which the encoder's sparse-to-dense step discards).
    """
    conv, bn = block[0], block[1]
    b, c, h, w = shape
    x = spconv.SparseConvTensor(x_occ, occupied.int(), [h, w], b)
    out_sites = sparse_conv(x, conv.weight)
    # fp32 (at least) for the BatchNorm, whatever the autocast dtype of the GEMMs
    y = out_sites.features.to(torch.promote_types(conv.weight.dtype, torch.float32))     # [S, Cout] on S
    num_sup = y.shape[0]
    site = out_sites.indices.long()
    table = torch.full((b * h * w,), num_sup, dtype=torch.long, device=x_occ.device)
    table[(site[:, 0] * h + site[:, 1]) * w + site[:, 2]] = torch.arange(num_sup, device=x_occ.device)

    positions = b * h * w
    rows = table[(cells[:, 0] * h + cells[:, 1]) * w + cells[:, 2]]     # num_sup: a cell outside S (conv 0)
    if not bn.training:
        y_cells = torch.cat([y, y.new_zeros(1, y.shape[1])])[rows]
        return F.relu((y_cells - bn.running_mean) * torch.rsqrt(bn.running_var + bn.eps) * bn.weight + bn.bias)
    out, mean, unbiased_var = SupportBatchNorm.apply(y, rows, bn.weight, bn.bias, positions, bn.eps,
                                                     synchronizes(bn))
    if bn.track_running_stats:
        with torch.no_grad():
            bn.num_batches_tracked.add_(1)
            momentum = bn.momentum if bn.momentum is not None else 1.0 / float(bn.num_batches_tracked)
            bn.running_mean.mul_(1 - momentum).add_(momentum * mean)
            bn.running_var.mul_(1 - momentum).add_(momentum * unbiased_var)
    return F.relu(out)


class BEVMAEDecoder(nn.Module):
    """BEV map → decoder → features gathered at the masked cells → L points and one density per cell."""

    def __init__(self, model_cfg, input_channels, predict_coords=True, predict_density=True, **kwargs):
        super().__init__()
        self.model_cfg = model_cfg
        settings = resolve("decoder", model_cfg, num_bev_features=input_channels)
        self.num_pred_points, self.decoder_type = int(settings["NUM_PRED_POINTS"]), settings["TYPE"]
        self.sparse = settings["SPARSE"]
        if self.decoder_type == "conv3x3":
            self.blocks = nn.Sequential(
                nn.Conv2d(input_channels, input_channels, 3, padding=1, bias=False),
                nn.BatchNorm2d(input_channels),
                nn.ReLU(),
            )
            self.support_conv = _SupportConv(input_channels)   # no parameters: runs self.blocks[0]'s weight
        elif self.decoder_type == "resblock":
            self.blocks = ResBlock(input_channels)
        else:  # transformer (the schema checks the name)
            self.blocks = WindowTransformerBlock(input_channels, window_size=int(settings["WINDOW_SIZE"]),
                                                 num_heads=int(settings["NUM_HEADS"]),
                                                 mlp_ratio=float(settings["MLP_RATIO"]))
        if not (predict_coords or predict_density):
            raise ValueError("BEVMAEDecoder: at least one of the coordinate and density heads is needed")
        self.coord_head = nn.Linear(input_channels, 3 * self.num_pred_points) if predict_coords else None
        self.density_head = nn.Linear(input_channels, 1) if predict_density else None

    def reads_encoded_tensor(self, device):
        """True when, on `device`, the decoder reads the encoder's sparse output itself (the sparse conv3x3), so the
        network can skip building the dense BEV map."""
        if self.decoder_type != "conv3x3" or self.sparse is False:
            return False
        return self.sparse is True or torch.device(device).type != "cuda"   # auto: sparse where it is faster

    def _cell_features(self, batch_dict, cells):
        """Decoded features [M, C] at `cells` (b, y, x)."""
        if self.reads_encoded_tensor(cells.device):
            spconv_cpu.apply_for(cells)
            occupied, x_occ, shape = occupied_rows(batch_dict)
            return support_conv3x3(self.blocks, self.support_conv, x_occ, occupied, shape, cells)
        bev = batch_dict["spatial_features"]
        if self.decoder_type == "transformer":
            return self._window_features(bev, cells)
        out = self.blocks(bev)
        return out[cells[:, 0], :, cells[:, 1], cells[:, 2]]

    def _window_features(self, bev, cells):
        block = self.blocks
        b, c, h, w = bev.shape
        ws = block.window_size
        n_h, n_w = block.grid(h, w)
        tokens, valid = block.partition(bev)
        window = (cells[:, 0] * n_h + cells[:, 1] // ws) * n_w + cells[:, 2] // ws
        used, slot = torch.unique(window, return_inverse=True)
        if used.numel() == 0:  # no masked cell: one window still runs (forward_windows takes no empty batch)
            used = torch.zeros(1, dtype=torch.long, device=bev.device)
        out = block.forward_windows(tokens[used], valid[used % (n_h * n_w)])
        position = (cells[:, 1] % ws) * ws + cells[:, 2] % ws
        return out[slot, position]

    def forward(self, batch_dict):
        cells = batch_dict["bev_mask_cells"].long()  # (b, cell_y, cell_x)
        feats = self._cell_features(batch_dict, cells)
        if self.coord_head is not None:
            batch_dict["bevmae_pred_points"] = self.coord_head(feats).view(-1, self.num_pred_points, 3)
        if self.density_head is not None:
            batch_dict["bevmae_pred_density"] = self.density_head(feats).squeeze(1)
        batch_dict["bevmae_zero"] = parameters_zero(self)   # for a batch without masked cells
        return batch_dict


