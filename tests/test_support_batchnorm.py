"""SupportBatchNorm against torch's BatchNorm of the whole zero-filled map, in float64: alone, and over two gloo
ranks against one BatchNorm of both ranks' positions."""
import os

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import torch.nn.functional as F

from pcdet_bevmae.models.support_batchnorm import SupportBatchNorm

CHANNELS, EPS = 6, 1e-5


def _case(seed, positions, num_sup):
    """Values y on `num_sup` of `positions` positions, and the cells read: a third of S, plus empty positions."""
    gen = torch.Generator().manual_seed(seed)
    support = torch.randperm(positions, generator=gen)[:num_sup]
    empty = torch.tensor(sorted(set(range(positions)) - set(support.tolist()))[:4])
    cells = torch.cat([support[::3], empty])
    where = {int(p): i for i, p in enumerate(support)}
    rows = torch.tensor([where.get(int(c), num_sup) for c in cells])
    y = (torch.randn(num_sup, CHANNELS, generator=gen, dtype=torch.float64) * 2 + 1).requires_grad_(True)
    grad_out = torch.randn(len(cells), CHANNELS, generator=gen, dtype=torch.float64)
    return support, cells, rows, y, grad_out


def _affine(seed):
    gen = torch.Generator().manual_seed(seed)
    weight = (torch.rand(CHANNELS, generator=gen, dtype=torch.float64) + 0.5).requires_grad_(True)
    bias = torch.randn(CHANNELS, generator=gen, dtype=torch.float64).requires_grad_(True)
    return weight, bias


def _dense_reference(cases, weight, bias):
    """torch's training BatchNorm over all positions of all cases (zeros off the support), read at the cells."""
    maps = [torch.zeros(n, CHANNELS, dtype=torch.float64).index_put((s,), y) for n, (s, _, _, y, _) in cases]
    whole = torch.cat(maps)
    running_mean, running_var = torch.zeros(CHANNELS, dtype=torch.float64), torch.ones(CHANNELS, dtype=torch.float64)
    out = F.batch_norm(whole, running_mean, running_var, weight, bias, True, 1.0, EPS)
    offsets = [0]
    for n, _ in cases[:-1]:
        offsets.append(offsets[-1] + n)
    outs = [out[o + c] for o, (_, (_, c, _, _, _)) in zip(offsets, cases)]
    loss = sum((o * g).sum() for o, (_, (_, _, _, _, g)) in zip(outs, cases))
    grads = torch.autograd.grad(loss, [y for _, (_, _, _, y, _) in cases] + [weight, bias])
    return outs, grads, running_mean, running_var


def test_one_rank_equals_batchnorm_of_the_zero_filled_map():
    case = _case(0, positions=84, num_sup=30)
    support, cells, rows, y, grad_out = case
    weight, bias = _affine(1)
    out, mean, unbiased_var = SupportBatchNorm.apply(y, rows, weight, bias, 84, EPS, False)
    grads = torch.autograd.grad((out * grad_out).sum(), (y, weight, bias))
    outs, ref_grads, running_mean, running_var = _dense_reference([(84, case)], weight, bias)
    torch.testing.assert_close(out, outs[0], rtol=1e-12, atol=1e-12)
    for got, want in zip(grads, ref_grads):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(mean, running_mean, rtol=1e-12, atol=1e-12)     # momentum 1: the batch's own
    torch.testing.assert_close(unbiased_var, running_var, rtol=1e-12, atol=1e-12)
    assert not mean.requires_grad and not unbiased_var.requires_grad


def test_empty_support():
    weight, bias = _affine(2)
    y = torch.zeros(0, CHANNELS, dtype=torch.float64, requires_grad=True)
    out, mean, _ = SupportBatchNorm.apply(y, torch.zeros(3, dtype=torch.long), weight, bias, 10, EPS, False)
    torch.testing.assert_close(out, bias.detach().expand(3, CHANNELS))          # all-zero map: x̂ = 0
    out.sum().backward()
    assert y.grad.shape == (0, CHANNELS) and torch.all(mean == 0)


def _worker(rank, port, out_file):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    positions, num_sup = ((84, 30), (60, 41))[rank]
    _, _, rows, y, grad_out = _case(rank, positions, num_sup)
    weight, bias = _affine(1)
    out, mean, unbiased_var = SupportBatchNorm.apply(y, rows, weight, bias, positions, EPS, True)
    grads = torch.autograd.grad((out * grad_out).sum(), (y, weight, bias))
    torch.save({"out": out.detach(), "grads": [g.detach() for g in grads], "mean": mean, "var": unbiased_var},
               f"{out_file}.{rank}")
    dist.barrier()  # both ranks done with their collectives: gloo can abort if one tears down first
    dist.destroy_process_group()


def test_two_ranks_equal_one_batchnorm_of_both_ranks_positions(tmp_path, free_port):
    out_file = tmp_path / "rank"
    mp.spawn(_worker, args=(free_port, str(out_file)), nprocs=2, join=True)
    ranks = [torch.load(f"{out_file}.{r}", weights_only=True) for r in range(2)]
    cases = [(84, _case(0, 84, 30)), (60, _case(1, 60, 41))]
    weight, bias = _affine(1)
    outs, ref_grads, running_mean, running_var = _dense_reference(cases, weight, bias)
    for r in range(2):
        torch.testing.assert_close(ranks[r]["out"], outs[r], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(ranks[r]["grads"][0], ref_grads[r], rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(ranks[r]["mean"], running_mean, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(ranks[r]["var"], running_var, rtol=1e-12, atol=1e-12)
    # the affine parameters' gradients stay per rank; their sum is the whole batch's
    for k in (1, 2):
        torch.testing.assert_close(ranks[0]["grads"][k] + ranks[1]["grads"][k], ref_grads[1 + k], rtol=1e-10,
                                   atol=1e-12)
