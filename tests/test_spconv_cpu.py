"""The spconv CPU patch: strided sparse convs agree with a dense conv3d (forward and backward) with several
threads, repeat exactly, and biased convs run in eval mode."""
import types

import numpy as np
import pytest
import spconv.pytorch as spconv
import torch

from pcdet_bevmae.backends import spconv_cpu

spconv_cpu.apply()  # these tests run spconv's own modules, not the package's encoders

SHAPE = [41, 128, 128]


def random_sites(n, seed):
    rng = np.random.default_rng(seed)
    sites = np.c_[rng.integers(0, SHAPE[0], n), rng.integers(0, SHAPE[1], n), rng.integers(0, SHAPE[2], n)]
    sites = np.unique(sites, axis=0)
    return torch.from_numpy(np.c_[np.zeros(len(sites)), sites].astype(np.int32))


def sparse_run(conv, coords, feats):
    conv.zero_grad()
    feats = feats.clone().requires_grad_(True)
    out = conv(spconv.SparseConvTensor(feats, coords, SHAPE, 1))
    (out.features ** 2).sum().backward()
    return out, feats.grad, conv.weight.grad.clone()


@pytest.mark.parametrize("padding", [1, (0, 1, 1)])
def test_strided_conv_matches_dense_conv_with_threads(padding):
    torch.set_num_threads(2)
    torch.manual_seed(0)
    coords = random_sites(5000, seed=1)
    feats = torch.randn(len(coords), 4)
    conv = spconv.SparseConv3d(4, 8, 3, stride=2, padding=padding, bias=False)
    out, grad_feats, grad_weight = sparse_run(conv, coords, feats)
    _, grad_feats2, grad_weight2 = sparse_run(conv, coords, feats)
    assert torch.equal(grad_weight, grad_weight2) and torch.equal(grad_feats, grad_feats2)

    # Dense reference: scatter the features into a grid, conv3d, read the sparse output sites.
    dense_feats = feats.clone().requires_grad_(True)
    idx = coords.long()
    grid = torch.zeros(*SHAPE, 4).index_put((idx[:, 1], idx[:, 2], idx[:, 3]), dense_feats)
    weight = conv.weight.detach().permute(0, 4, 1, 2, 3).contiguous().requires_grad_(True)  # KRSC → OIDHW
    dense_out = torch.nn.functional.conv3d(grid.permute(3, 0, 1, 2)[None], weight, stride=2, padding=padding)[0]
    out_idx = out.indices.long()
    at_sites = dense_out[:, out_idx[:, 1], out_idx[:, 2], out_idx[:, 3]].T
    assert torch.allclose(at_sites, out.features, atol=1e-5)
    (at_sites ** 2).sum().backward()
    assert torch.allclose(dense_feats.grad, grad_feats, atol=1e-4)
    assert torch.allclose(weight.grad.permute(0, 2, 3, 4, 1), grad_weight, rtol=1e-4, atol=1e-3)


def test_biased_conv_runs_in_eval_mode():
    torch.manual_seed(0)
    coords = random_sites(500, seed=2)
    feats = torch.randn(len(coords), 4)
    conv = spconv.SubMConv3d(4, 4, 3, padding=1, bias=True)
    train_out = conv(spconv.SparseConvTensor(feats, coords, SHAPE, 1)).features
    conv.eval()
    eval_out = conv(spconv.SparseConvTensor(feats, coords, SHAPE, 1)).features
    assert torch.allclose(train_out, eval_out)
    no_bias = train_out - conv.bias.detach()
    assert not torch.allclose(no_bias, eval_out)


def test_conv_stack_repeats_bit_for_bit_with_two_threads():
    """Submanifold, strided and inverse convs, forward and backward, with 2 threads: every output and gradient
    identical call to call (spconv's CPU scatter-add raced with more than one thread; the patch serialises it)."""
    from spconv.pytorch import ops

    assert isinstance(ops.SpconvOps.scatter_add_cpu, types.FunctionType)   # the wrapper, not the raw builtin
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.manual_seed(0)
        shape = [41, 256, 256]
        rng = np.random.default_rng(1)
        sites = np.unique(np.c_[rng.integers(0, 41, 30000), rng.integers(0, 256, 30000),
                                rng.integers(0, 256, 30000)], axis=0)
        coords = torch.from_numpy(np.c_[np.zeros(len(sites)), sites].astype(np.int32))
        feats = torch.randn(len(coords), 16)
        net = spconv.SparseSequential(
            spconv.SubMConv3d(16, 16, 3, padding=1, bias=False, indice_key="s1"),
            spconv.SparseConv3d(16, 32, 3, stride=2, padding=1, bias=False, indice_key="d1"),
            spconv.SubMConv3d(32, 32, 3, padding=1, bias=False, indice_key="s2"),
            spconv.SparseInverseConv3d(32, 16, 3, indice_key="d1", bias=False))

        def run():
            net.zero_grad()
            f = feats.clone().requires_grad_(True)
            out = net(spconv.SparseConvTensor(f, coords, shape, 1))
            (out.features ** 2).sum().backward()
            return [out.features.detach(), f.grad] + [p.grad.clone() for p in net.parameters()]

        first = run()
        for _ in range(4):
            assert all(torch.equal(a, b) for a, b in zip(first, run()))
    finally:
        torch.set_num_threads(before)
