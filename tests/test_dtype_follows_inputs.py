"""Every tensor made inside the model, the loss and the decoders takes its dtype (and device) from its inputs.

The CPU-visible twin of a device mismatch on CUDA: a bare `torch.zeros(n)` lands on the CPU in fp32 while the
model is on the GPU. Here the model is moved to float64 and a whole training step runs under a
TorchFunctionMode that records every floating tensor any torch function returns; none may be other than
float64.
"""
import pytest
import torch
from torch.overrides import TorchFunctionMode

from conftest import make_tiny_cfg
from pcdet_bevmae.datasets.dataset import collate_batch
from pcdet_bevmae.engine.trainer import load_data_to_device
from test_ablations import tiny_voxel_cfg
from test_models import ListDataset, build_model, random_scans


class FloatDtypeRecorder(TorchFunctionMode):
    def __init__(self, dtype):
        super().__init__()
        self.dtype, self.other = dtype, {}

    def __torch_function__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for value in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(value, torch.Tensor) and value.is_floating_point() and value.dtype != self.dtype:
                self.other.setdefault(getattr(func, "__qualname__", repr(func)), value.dtype)
        return out


VARIANTS = {
    "conv3x3": {"SPARSE": False},
    "conv3x3_sparse": {"SPARSE": True},
    "resblock": {"TYPE": "resblock"},
    "transformer": {"TYPE": "transformer"},
}


@pytest.mark.parametrize("variant", [*VARIANTS, "voxel_mae"])
def test_a_float64_training_step_keeps_every_tensor_float64(variant, one_thread):
    if variant == "voxel_mae":
        cfg = tiny_voxel_cfg()
    else:
        cfg = make_tiny_cfg()
        cfg.MODEL.DECODER.update(VARIANTS[variant])
    dataset = ListDataset(cfg, random_scans(2, seed=1))
    model = build_model(cfg, dataset).double()
    model.train()
    batch = load_data_to_device(collate_batch([dataset[0], dataset[1]]), "cpu", float_dtype=torch.float64)

    recorder = FloatDtypeRecorder(torch.float64)
    with recorder:
        ret, tb_dict, _ = model(batch)
        ret["loss"].backward()
    assert recorder.other == {}, f"tensors made in another dtype: {recorder.other}"
    assert ret["loss"].dtype == torch.float64 and tb_dict["loss_coord"] > 0
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert len(grads) == len(list(model.parameters()))
    assert all(g.dtype == torch.float64 for g in grads)


def test_the_recorder_catches_a_bare_float32_tensor():
    recorder = FloatDtypeRecorder(torch.float64)
    with recorder:
        x = torch.ones(3, dtype=torch.float64)
        _ = x + torch.zeros(3)            # the kind of slip the test is for
    assert recorder.other
