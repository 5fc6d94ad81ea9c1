"""CPU synchronised BatchNorm across two gloo ranks equals plain BatchNorm over the whole batch (float64)."""
import os

import numpy as np
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from easydict import EasyDict

from pcdet_bevmae.backends import spconv_cpu
from pcdet_bevmae.models.sync_bn import CPUSyncBatchNorm, convert_sync_batchnorm
from pcdet_bevmae.models.encoders import VoxelBackBone8x

spconv_cpu.apply()  # the encoder's layers run one by one, not through its forward (also in the spawned ranks)

GRID = np.array([64, 64, 40])


def _samples():
    rng = np.random.default_rng(0)
    out = []
    for n in (2500, 4000):
        sites = np.unique(np.c_[rng.integers(0, 40, n), rng.integers(0, 64, n), rng.integers(0, 64, n)], axis=0)
        out.append((sites.astype(np.int32), torch.from_numpy(rng.normal(2, 1, (len(sites), 5)))))
    return out


def _encoder_grads(encoder, samples):
    import spconv.pytorch as spconv

    coords = np.concatenate([np.c_[np.full(len(s[0]), b), s[0]] for b, s in enumerate(samples)]).astype(np.int32)
    x = spconv.SparseConvTensor(torch.cat([s[1] for s in samples]), torch.from_numpy(coords),
                                encoder.sparse_shape, len(samples))
    for layer in (encoder.conv_input, encoder.conv1, encoder.conv2, encoder.conv3, encoder.conv4, encoder.conv_out):
        x = layer(x)
    (x.features ** 3).sum().backward()
    return {k: p.grad.clone() for k, p in encoder.named_parameters()}


def _worker(rank, port, out_file):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    torch.manual_seed(0)
    encoder = convert_sync_batchnorm(VoxelBackBone8x(EasyDict(), 5, GRID), torch.device("cpu")).double().train()
    grads = _encoder_grads(encoder, [_samples()[rank]])
    for grad in grads.values():
        dist.all_reduce(grad)
    if rank == 0:
        torch.save({"grads": grads, "running_var": encoder.conv4[0][1].running_var.clone()}, out_file)
    dist.barrier()  # both ranks done with their collectives: gloo can abort if one tears down first
    dist.destroy_process_group()


def test_two_rank_sync_bn_equals_whole_batch_bn(tmp_path, free_port):
    out_file = tmp_path / "grads.pt"
    mp.spawn(_worker, args=(free_port, str(out_file)), nprocs=2, join=True)
    synced = torch.load(out_file, weights_only=True)

    torch.manual_seed(0)
    encoder = VoxelBackBone8x(EasyDict(), 5, GRID).double().train()
    reference = _encoder_grads(encoder, _samples())
    assert isinstance(synced, dict) and synced["grads"].keys() == reference.keys()
    for key, grad in reference.items():
        assert torch.allclose(synced["grads"][key], grad, rtol=1e-6, atol=1e-9 * grad.abs().max()), key
    assert torch.allclose(synced["running_var"], encoder.conv4[0][1].running_var, rtol=1e-9)


def test_cpu_sync_bn_keeps_batchnorm_state_dict_and_works_alone():
    bn = torch.nn.BatchNorm2d(3)
    converted = convert_sync_batchnorm(torch.nn.Sequential(bn), torch.device("cpu"))
    assert isinstance(converted[0], CPUSyncBatchNorm)
    assert converted.state_dict().keys() == torch.nn.Sequential(bn).state_dict().keys()
    x = torch.randn(2, 3, 4, 5)
    assert torch.allclose(converted(x), torch.nn.Sequential(torch.nn.BatchNorm2d(3))(x), atol=1e-6)
