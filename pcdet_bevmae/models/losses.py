"""BEV-MAE losses, computed sparsely over ragged per-cell point sets."""
import numba
import numpy as np
import torch
import torch.nn.functional as F

from .amp import float32_outside_autocast


@numba.njit(cache=True, nogil=True)
def _nearest_pairs_kernel(pred, gt, gt_cell, nearest_pred, nearest_gt):
    """One pass over the target points: the same pairs as `_nearest_pairs_torch` (first index on ties)."""
    num_pred = pred.shape[1]
    best = np.full(nearest_gt.shape, np.inf, dtype=pred.dtype)
    for i in range(gt.shape[0]):
        cell = gt_cell[i]
        closest, closest_l = np.inf, 0
        for l in range(num_pred):
            d0 = gt[i, 0] - pred[cell, l, 0]
            d1 = gt[i, 1] - pred[cell, l, 1]
            d2 = gt[i, 2] - pred[cell, l, 2]
            sq = d0 * d0 + d1 * d1 + d2 * d2
            if sq < closest:
                closest, closest_l = sq, l
            if sq < best[cell, l]:
                best[cell, l] = sq
                nearest_gt[cell, l] = i
        nearest_pred[i] = closest_l


def _nearest_pairs(pred, gt, gt_cell):
    """Without gradients: for each target point the index of its nearest prediction in its cell [N], and for each
    prediction (cell, l) the index of its nearest target point in that cell [M, L] (N where the cell has none).
    On CPU tensors one compiled pass; elsewhere `_nearest_pairs_torch`."""
    if pred.device.type != "cpu":
        return _nearest_pairs_torch(pred, gt, gt_cell)
    num_cells, num_pred, _ = pred.shape
    nearest_pred = np.empty(gt.shape[0], dtype=np.int64)
    nearest_gt = np.full((num_cells, num_pred), gt.shape[0], dtype=np.int64)
    with torch.no_grad():
        _nearest_pairs_kernel(pred.detach().numpy(), gt.detach().to(pred.dtype).numpy(), gt_cell.numpy(),
                              nearest_pred, nearest_gt)
    return torch.from_numpy(nearest_pred), torch.from_numpy(nearest_gt)


def _nearest_pairs_torch(pred, gt, gt_cell):
    """`_nearest_pairs` in torch ops, for any device. The [N, L] squared distances are built one coordinate at a
    time; no [N, L, 3] tensor is kept."""
    num_cells, num_pred, _ = pred.shape
    num_gt = gt.shape[0]
    with torch.no_grad():
        sq_dist = gt.new_zeros(num_gt, num_pred)
        for d in range(3):
            sq_dist += (gt[:, d:d + 1] - pred[:, :, d][gt_cell]) ** 2
        nearest_pred = sq_dist.argmin(dim=1)
        index = gt_cell.unsqueeze(1).expand(-1, num_pred)
        best = torch.full((num_cells, num_pred), float("inf"), dtype=sq_dist.dtype, device=pred.device)
        best = best.scatter_reduce(0, index, sq_dist, reduce="amin", include_self=True)
        rows = torch.arange(num_gt, device=pred.device).unsqueeze(1).expand(-1, num_pred)
        candidates = torch.where(sq_dist == best[gt_cell], rows, torch.full_like(rows, num_gt))
        nearest_gt = torch.full((num_cells, num_pred), num_gt, dtype=torch.long, device=pred.device)
        nearest_gt = nearest_gt.scatter_reduce(0, index, candidates, reduce="amin", include_self=True)
    return nearest_pred, nearest_gt


@float32_outside_autocast
def masked_chamfer(pred, gt, gt_cell):
    """Mean over cells of the two-sided Chamfer distance (mean-min squared L2 each way).

    pred: [M, L, 3] predicted points per cell; gt: [N, 3] target points; gt_cell: [N] long, the cell of each
    target point, in 0..M-1, every cell holding at least one point (a cell without any contributes 0). Cost
    O(N * L); nothing is padded.

    The nearest pairs are found without gradients, then the loss is evaluated on those pairs only: the same value
    and the same gradient as differentiating through the minima (away from exact ties), while autograd keeps
    O(N + M * L) values instead of the O(N * L * 3) differences of every pair. Runs in fp32 under autocast.
    """
    num_cells, num_pred, _ = pred.shape
    gt_cell = gt_cell.long()
    nearest_pred, nearest_gt = _nearest_pairs(pred, gt, gt_cell)

    gt_count = torch.bincount(gt_cell, minlength=num_cells).clamp_min(1).to(pred.dtype)
    gt_sq = ((gt - pred[gt_cell, nearest_pred]) ** 2).sum(dim=1)                        # [N]
    gt_to_pred = torch.zeros(num_cells, dtype=pred.dtype, device=pred.device).index_add(0, gt_cell, gt_sq) / gt_count

    has_gt = nearest_gt < gt.shape[0]
    gt_ext = torch.cat([gt, gt.new_zeros(1, 3)])
    pred_sq = ((pred - gt_ext[nearest_gt]) ** 2).sum(dim=-1) * has_gt                   # [M, L]
    pred_to_gt = pred_sq.mean(dim=1)
    return (gt_to_pred + pred_to_gt).mean()


@float32_outside_autocast
def density_loss(pred, target):
    return F.smooth_l1_loss(pred, target, beta=1.0, reduction="mean")


def parameters_zero(module):
    """A zero that keeps every parameter of `module` in the graph (gradients stay defined, and DDP sees every
    parameter used) when a batch has nothing to score. Computed from the parameters, not from the activations:
    no pass over a feature map, and no fp16 sum of one that could overflow to inf (inf * 0 is NaN)."""
    return sum(p.sum() for p in module.parameters()) * 0.0
