"""BEV-MAE losses, computed sparsely over ragged per-cell point sets."""
import torch
import torch.nn.functional as F


def masked_chamfer(pred, gt, gt_cell):
    """Mean over cells of the two-sided Chamfer distance (mean-min squared L2 each way).

    pred: [M, L, 3] predicted points per cell; gt: [N, 3] target points; gt_cell: [N] long, the cell of each
    target point, in 0..M-1, every cell holding at least one point. Cost O(N * L); nothing is padded.
    """
    num_cells, num_pred, _ = pred.shape
    gt_cell = gt_cell.long()
    sq_dist = ((gt.unsqueeze(1) - pred[gt_cell]) ** 2).sum(dim=-1)  # [N, L]

    gt_count = torch.bincount(gt_cell, minlength=num_cells).clamp_min(1).to(pred.dtype)
    gt_to_pred = torch.zeros(num_cells, dtype=pred.dtype, device=pred.device)
    gt_to_pred = gt_to_pred.index_add(0, gt_cell, sq_dist.min(dim=1).values) / gt_count

    index = gt_cell.unsqueeze(1).expand(-1, num_pred)
    pred_min = torch.zeros(num_cells, num_pred, dtype=pred.dtype, device=pred.device)
    pred_min = pred_min.scatter_reduce(0, index, sq_dist, reduce="amin", include_self=False)
    pred_to_gt = pred_min.mean(dim=1)
    return (gt_to_pred + pred_to_gt).mean()


def density_loss(pred, target):
    return F.smooth_l1_loss(pred, target, beta=1.0, reduction="mean")
