"""Synchronized BatchNorm on any device.

torch's SyncBatchNorm runs only on GPUs. On CPU (gloo) the batch statistics are all-reduced here with a
differentiable all-reduce instead (also used by the sparse decoder's BatchNorm, see models/decoders.py). Parameter and buffer names are those of BatchNorm,
so checkpoints are unchanged.
"""
import torch
import torch.nn as nn

from ..backends.dist import all_reduce_sum_, world_size


class _AllReduceSum(torch.autograd.Function):
    """Sum over ranks; the gradient of a sum over ranks is the sum of the ranks' gradients."""

    @staticmethod
    def forward(ctx, tensor):
        return all_reduce_sum_(tensor.clone())

    @staticmethod
    def backward(ctx, grad):
        return all_reduce_sum_(grad.clone())


def synchronizes(bn):
    """Whether `bn` is a synchronised BatchNorm (torch's or ours) in a running job of several ranks."""
    return isinstance(bn, (nn.SyncBatchNorm, CPUSyncBatchNorm)) and bn.training and world_size() > 1


class CPUSyncBatchNorm(nn.modules.batchnorm._BatchNorm):
    def _check_input_dim(self, input):
        if input.dim() < 2:
            raise ValueError(f"expected at least 2-D input, got {input.dim()}-D")

    def forward(self, input):
        if not (self.training and world_size() > 1):
            return nn.functional.batch_norm(
                input, self.running_mean, self.running_var, self.weight, self.bias,
                self.training or not self.track_running_stats, self.momentum, self.eps)
        channels = input.shape[1]
        dims = [0] + list(range(2, input.dim()))
        shape = [1, channels] + [1] * (input.dim() - 2)
        # Two passes (mean, then centred squares): E[x^2] - E[x]^2 loses precision when |mean| >> std.
        count = torch.tensor([float(input.numel() // channels)], dtype=input.dtype, device=input.device)
        sums = _AllReduceSum.apply(torch.cat([input.sum(dim=dims), count]))
        total = sums[-1]
        mean = sums[:channels] / total
        centred = input - mean.view(shape)
        var = _AllReduceSum.apply((centred * centred).sum(dim=dims)) / total
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                unbiased = var * total / (total - 1).clamp_min(1)
                self.running_mean.mul_(1 - self.momentum).add_(self.momentum * mean)
                self.running_var.mul_(1 - self.momentum).add_(self.momentum * unbiased)
        out = centred / torch.sqrt(var.view(shape) + self.eps)
        if self.affine:
            out = out * self.weight.view(shape) + self.bias.view(shape)
        return out


def convert_sync_batchnorm(module, device):
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    return _convert_cpu(module)


def _convert_cpu(module):
    out = module
    if isinstance(module, nn.modules.batchnorm._BatchNorm):
        out = CPUSyncBatchNorm(module.num_features, module.eps, module.momentum, module.affine,
                               module.track_running_stats)
        out.load_state_dict(module.state_dict())
        out.train(module.training)
    for name, child in module.named_children():
        out.add_module(name, _convert_cpu(child))
    return out
