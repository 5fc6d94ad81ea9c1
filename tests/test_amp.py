"""The encoder's first layer stays fp32 under AMP while its state_dict stays stock."""
import numpy as np
import spconv.pytorch as spconv
import torch
from easydict import EasyDict

import pcdet_bevmae  # noqa: F401
from pcdet_bevmae.models.amp import keep_input_layer_fp32
from pcdet_bevmae.models.encoders import VoxelResBackBone8x


def test_input_layer_runs_in_fp32_on_half_features():
    torch.manual_seed(0)
    encoder = VoxelResBackBone8x(EasyDict(), 5, np.array([32, 32, 40]))
    keys = list(encoder.state_dict())
    rng = np.random.default_rng(0)
    sites = np.unique(np.c_[rng.integers(0, 41, 300), rng.integers(0, 32, 300), rng.integers(0, 32, 300)], axis=0)
    coords = torch.from_numpy(np.c_[np.zeros(len(sites)), sites].astype(np.int32))
    feats = torch.randn(len(sites), 5)
    reference = encoder.conv_input(spconv.SparseConvTensor(feats, coords, encoder.sparse_shape, 1)).features

    half = spconv.SparseConvTensor(feats.to(torch.bfloat16), coords, encoder.sparse_shape, 1)
    try:
        encoder.conv_input(half)
        raised = False
    except (RuntimeError, AssertionError, TypeError, ValueError):
        raised = True
    assert raised, "without the wrapper, low-precision features should not pass through the fp32 layer"

    keep_input_layer_fp32(encoder)
    keep_input_layer_fp32(encoder)  # idempotent
    out = encoder.conv_input(half).features
    assert out.dtype == torch.float32
    assert torch.allclose(out, reference, atol=0.05)  # bf16 rounding of the inputs only
    assert list(encoder.state_dict()) == keys
