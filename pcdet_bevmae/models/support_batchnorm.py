"""Training-mode BatchNorm of a map that is zero outside a support S, read at some cells only.

The sparse conv3x3 decoder (models/decoders.py) holds its conv's values y [S, C] on S; the dense map it stands
for has N positions, N - |S| of them zero. BatchNorm's statistics over all N follow from y and the count of
zeros, and its output is wanted at the masked cells only. One autograd function does the statistics, the
normalisation at the cells and the analytic backward, so the gradient for y is one [S, C] tensor (autograd
through the same formulas keeps four or five of them alive at once, the step's memory peak).

With x̂ = (y - mean) * rstd and g the gradient at the cells (zero at every other position):
    dL/dy = weight * rstd * (g - sum(g) / N - x̂ * sum(g x̂) / N)    at every row of S,
    dL/dweight = sum(g x̂),  dL/dbias = sum(g),
the sums over the cells (a cell outside S has y = 0). Under --sync_bn the statistics and the two sums that
dL/dy needs are summed over the ranks, as a synchronised BatchNorm of the dense map does; dL/dweight and
dL/dbias stay this rank's (DDP averages them).
"""
import torch

from ..backends.dist import all_reduce_sum_


def _sum_over_ranks(tensor, synchronized):
    return all_reduce_sum_(tensor) if synchronized else tensor


class SupportBatchNorm(torch.autograd.Function):
    """apply(y [S, C], rows [M] long, weight [C], bias [C], positions, eps, synchronized) →
    (out [M, C], mean [C], unbiased_var [C]): BatchNorm at M cells whose rows of y are `rows` (S for a cell
    outside S), over `positions` positions of this rank (of all ranks' when `synchronized`); mean and the
    unbiased variance are for the running statistics, not differentiable."""

    @staticmethod
    def forward(ctx, y, rows, weight, bias, positions, eps, synchronized):
        with torch.autocast(y.device.type, enabled=False):       # fp32 statistics whatever the GEMMs ran in
            return SupportBatchNorm._forward(ctx, y, rows, weight, bias, positions, eps, synchronized)

    @staticmethod
    def _forward(ctx, y, rows, weight, bias, positions, eps, synchronized):
        num_sup, channels = y.shape
        if synchronized:
            # two passes (mean, then centred squares), summed over the ranks
            sums = _sum_over_ranks(torch.cat([y.sum(0), y.new_tensor([float(positions)])]), True)
            count = float(sums[-1])
            mean = sums[:-1] / count
            var = _sum_over_ranks(((y - mean) ** 2).sum(0) + (positions - num_sup) * mean ** 2, True) / count
        else:
            count = float(positions)
            if num_sup:
                var_sup, mean_sup = torch.var_mean(y, dim=0, correction=0)       # over S, one fused pass
            else:
                var_sup = mean_sup = y.new_zeros(channels)
            mean = mean_sup * (num_sup / count)
            # sum over all N of (y - mean)^2 = |S| (var_S + (mean_S - mean)^2) + (N - |S|) mean^2
            var = (num_sup * (var_sup + (mean_sup - mean) ** 2) + (count - num_sup) * mean ** 2) / count
        rstd = torch.rsqrt(var + eps)
        inside = rows < num_sup
        xhat = y.index_select(0, rows.clamp(max=max(num_sup - 1, 0))) if num_sup else y.new_zeros(len(rows), channels)
        xhat.masked_fill_(~inside[:, None], 0.0).sub_(mean).mul_(rstd)     # a cell outside S: y = 0
        out = torch.addcmul(bias, xhat, weight)
        ctx.save_for_backward(y, rows, inside, xhat, weight, mean, rstd)
        ctx.count, ctx.synchronized = count, synchronized
        unbiased_var = var * (count / max(count - 1.0, 1.0))
        ctx.mark_non_differentiable(mean, unbiased_var)
        return out, mean, unbiased_var

    @staticmethod
    def backward(ctx, grad_out, _grad_mean, _grad_var):
        y, rows, inside, xhat, weight, mean, rstd = ctx.saved_tensors
        grad_bias = grad_out.sum(0)
        grad_weight = (grad_out * xhat).sum(0)
        grad_y = None
        # every rank joins the all-reduce, whatever it needs
        sums = _sum_over_ranks(torch.stack([grad_bias, grad_weight]), ctx.synchronized) / ctx.count
        if ctx.needs_input_grad[0]:
            grad_y = (y - mean).mul_(-sums[1] * rstd).sub_(sums[0])            # -(x̂ sum(g x̂) + sum(g)) / N
            grad_y.index_add_(0, rows[inside], grad_out[inside])
            grad_y.mul_(weight * rstd)
        return grad_y, None, grad_weight, grad_bias, None, None, None
