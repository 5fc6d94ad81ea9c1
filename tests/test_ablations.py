"""The paper's ablation variants: each config loads and differs from the base exactly by its switch, and each
variant builds, runs a step and changes what it should, checked against independent computations.

Geometry: the conftest's tiny range (64 x 64 x 40 fine voxels of 0.1 x 0.1 x 0.15 m, 8 x 8 BEV cells of 0.8 m).
"""
import math
from collections import defaultdict

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from easydict import EasyDict

from conftest import REPO, TINY_RANGE, decoded_map, make_tiny_cfg
from pcdet_bevmae.backends import spconv_cpu
from pcdet_bevmae.config import ConfigError, cfg_from_yaml_file, to_plain
from pcdet_bevmae.datasets.dataset import collate_batch
from pcdet_bevmae.models.decoders import BEVMAEDecoder
from pcdet_bevmae.schema import validate_config
from test_losses import brute_chamfer
from test_masking import (brute_voxel, expected_mask_count, points_in_voxels, random_cells,
                          random_voxels_in_cells)
from test_models import ListDataset, batch_of, build_model, random_scans

spconv_cpu.apply()  # some tests run the decoders' sparse convs alone, without an encoder's forward before them

ABLATION_DIR = REPO / "cfgs" / "waymo" / "ablations"
VOXEL = np.array([0.1, 0.1, 0.15])
BEV_STEP = "DATA_CONFIG.DATA_PROCESSOR[bev_mae_masking]"
VOXEL_STEP = "DATA_CONFIG.DATA_PROCESSOR[voxel_mae_masking]"
ABSENT = "<absent>"

# file -> every value that differs from cfgs/waymo/bevmae_pretrain_paper.yaml (the paper's recipe) once both are
# validated
EXPECTED_DIFF = {
    # component table
    "components_coord_absolute": {f"{BEV_STEP}.COORD_TARGET": "absolute", "MODEL.LOSS.W_DENSITY": 0.0},
    "components_coord_normalized": {"MODEL.LOSS.W_DENSITY": 0.0},
    "components_density": {"MODEL.LOSS.W_COORD": 0.0},
    "components_num_points": {f"{BEV_STEP}.DENSITY_TARGET": "num_points", "MODEL.LOSS.W_COORD": 0.0},
    "components_no_token": {"MODEL.VFE.POINT_TOKEN": False},
    "components_full": {},
    # decoder table
    "decoder_conv3x3": {},
    "decoder_resblock": {"MODEL.DECODER.TYPE": "resblock"},
    "decoder_transformer": {"MODEL.DECODER.TYPE": "transformer", "MODEL.DECODER.WINDOW_SIZE": 8,
                            "MODEL.DECODER.NUM_HEADS": 8, "MODEL.DECODER.MLP_RATIO": 4.0},
    # masking-strategy table
    "masking_bev": {},
    "masking_voxel": {
        **{f"{BEV_STEP}.{k}": ABSENT for k in ("NAME", "MASK_RATIO", "BEV_STRIDE", "CELL_SIZE", "COORD_TARGET",
                                               "DENSITY_TARGET")},
        f"{VOXEL_STEP}.NAME": "voxel_mae_masking", f"{VOXEL_STEP}.MASK_RATIO": 0.7,
        f"{VOXEL_STEP}.COORD_TARGET": "normalized",
        "MODEL.NAME": "VoxelMAE", "MODEL.VFE.NAME": "MeanVFE", "MODEL.VFE.POINT_TOKEN": False,
        "MODEL.DECODER.NAME": "VoxelMAEDecoder", "MODEL.DECODER.TYPE": "sparse_inverse",
        "MODEL.DECODER.NUM_PRED_POINTS": 5, "MODEL.DECODER.SPARSE": ABSENT, "MODEL.LOSS.W_DENSITY": 0.0},
    # masking-ratio table
    **{f"mask_ratio_{int(r * 100)}": ({f"{BEV_STEP}.MASK_RATIO": r} if r != 0.7 else {}) for r in (0.5, 0.6, 0.7, 0.8)},
}


def flatten(node, prefix=""):
    """Dotted keys → values; DATA_PROCESSOR list entries are keyed by their NAME."""
    out = {}
    if isinstance(node, dict):
        for key, val in node.items():
            if key == "_BASE_CONFIG_":
                continue
            out.update(flatten(val, f"{prefix}.{key}" if prefix else key))
    elif isinstance(node, list) and node and all(isinstance(v, dict) and "NAME" in v for v in node):
        for val in node:
            out.update(flatten(val, f"{prefix}[{val['NAME']}]"))
    else:
        out[prefix] = node
    return out


def load_ablation(name):
    return validate_config(cfg_from_yaml_file(ABLATION_DIR / f"{name}.yaml"))


def test_ablation_folder_has_one_config_per_table_row():
    assert sorted(p.stem for p in ABLATION_DIR.glob("*.yaml")) == sorted(EXPECTED_DIFF)


@pytest.mark.parametrize("name", sorted(EXPECTED_DIFF))
def test_ablation_config_validates_and_differs_by_its_switch_only(name, monkeypatch):
    monkeypatch.chdir(REPO / "tools")  # loads from another folder too (the base path resolves upwards)
    base = flatten(to_plain(validate_config(cfg_from_yaml_file(REPO / "cfgs/waymo/bevmae_pretrain_paper.yaml"))))
    text = (ABLATION_DIR / f"{name}.yaml").read_text()
    assert text.count("_BASE_CONFIG_: cfgs/waymo/bevmae_pretrain_paper.yaml") == 1
    got = flatten(to_plain(load_ablation(name)))
    diff = {k: got.get(k, ABSENT) for k in set(base) | set(got) if base.get(k, ABSENT) != got.get(k, ABSENT)}
    assert diff == EXPECTED_DIFF[name]


def test_ablation_configs_build_the_variant(tiny_cfg):
    """The switch reaches the network: the decoder block, the heads, the token, the model class."""
    ds = ListDataset(make_tiny_cfg(), random_scans(1), training=False)
    built = {}
    for name in ("decoder_resblock", "decoder_transformer", "components_density", "components_coord_normalized",
                 "components_no_token", "masking_voxel"):
        cfg = load_ablation(name)
        built[name] = build_model(cfg, ds)
    assert type(built["decoder_resblock"].bevmae_decoder.blocks).__name__ == "ResBlock"
    assert type(built["decoder_transformer"].bevmae_decoder.blocks).__name__ == "WindowTransformerBlock"
    assert built["components_density"].bevmae_decoder.coord_head is None
    assert built["components_coord_normalized"].bevmae_decoder.density_head is None
    assert not hasattr(built["components_no_token"].vfe, "bevmae_token")
    assert type(built["masking_voxel"]).__name__ == "VoxelMAE"
    from pcdet_bevmae.engine.optimization import build_optimizer

    for name, model in built.items():   # adam_onecycle gathers leaf-module parameters: every one is trained
        optimizer = build_optimizer(model, load_ablation(name).OPTIMIZATION)
        in_groups = [p for g in optimizer.param_groups for p in g["params"]]
        assert len(in_groups) == len({id(p) for p in in_groups}), name
        assert {id(p) for p in in_groups} == {id(p) for p in model.parameters()}, name


@pytest.mark.parametrize("change,match", [
    (lambda c: c.MODEL.DECODER.update(TYPE="mlp"), "DECODER.TYPE"),
    (lambda c: c.MODEL.DECODER.update(TYPE="transformer", NUM_HEADS=7), "NUM_HEADS"),
    (lambda c: c.MODEL.DECODER.update(TYPE="transformer", WINDOW_SIZE=0), "WINDOW_SIZE"),
    (lambda c: c.MODEL.DECODER.update(TYPE="transformer", MLP_RATIO=-1), "MLP_RATIO"),
    (lambda c: c.MODEL.DECODER.update(TYPE="resblock", SPARSE=True), "SPARSE"),
    (lambda c: c.MODEL.DECODER.update(SPARSE="yes"), "SPARSE"),
    (lambda c: c.MODEL.DECODER.update(NAME="VoxelMAEDecoder"), "DECODER.NAME"),
    (lambda c: c.MODEL.update(NAME="PointMAE"), "MODEL.NAME"),
])
def test_decoder_and_model_switches_rejected_with_the_key(change, match):
    cfg = make_tiny_cfg()
    change(cfg)
    with pytest.raises(ConfigError, match=match):
        validate_config(cfg)


def tiny_voxel_cfg(ratio=0.7, coord_target="normalized", max_points=5):
    """masking_voxel.yaml on the tiny range, no augmentation, no shuffling."""
    cfg = load_ablation("masking_voxel")
    data = cfg.DATA_CONFIG
    data.POINT_CLOUD_RANGE = list(TINY_RANGE)
    data.DATA_AUGMENTOR.AUG_CONFIG_LIST = []
    steps = {s.NAME: s for s in data.DATA_PROCESSOR}
    steps["shuffle_points"].SHUFFLE_ENABLED = EasyDict(train=False, test=False)
    steps["transform_points_to_voxels"].MAX_POINTS_PER_VOXEL = max_points
    steps["transform_points_to_voxels"].MAX_NUMBER_OF_VOXELS = EasyDict(train=20000, test=20000)
    steps["voxel_mae_masking"].update(MASK_RATIO=ratio, COORD_TARGET=coord_target)
    return validate_config(cfg)


@pytest.mark.parametrize("change,match", [
    (lambda c: c.MODEL.LOSS.update(W_DENSITY=1.0), "W_DENSITY"),
    (lambda c: c.MODEL.VFE.update(NAME="PointTokenVFE", POINT_TOKEN=True), "POINT_TOKEN"),
    (lambda c: c.MODEL.DECODER.update(TYPE="conv3x3"), "sparse_inverse"),
    (lambda c: c.MODEL.update(NAME="BEVMAE"), "bev_mae_masking"),
    (lambda c: c.DATA_CONFIG.DATA_PROCESSOR.append(EasyDict(NAME="bev_mae_masking")), "remove"),
    (lambda c: c.DATA_CONFIG.DATA_PROCESSOR[-1].update(MASK_RATIO=1.0), "MASK_RATIO"),
    (lambda c: c.DATA_CONFIG.DATA_PROCESSOR[-1].update(COORD_TARGET="metres"), "COORD_TARGET"),
])
def test_voxel_mae_config_checks(change, match):
    cfg = tiny_voxel_cfg()
    change(cfg)
    with pytest.raises(ConfigError, match=match):
        validate_config(cfg)


# ---------------------------------------------------------------------------------------------- decoders

def bev_map(seed, shape=(2, 16, 6, 9), empty_fraction=0.6, dtype=torch.float64):
    """A BEV map whose empty cells are exactly zero (as HeightCompression leaves them)."""
    gen = torch.Generator().manual_seed(seed)
    bev = torch.randn(*shape, generator=gen, dtype=dtype)
    empty = torch.rand(shape[0], 1, shape[2], shape[3], generator=gen) < empty_fraction
    return bev.masked_fill(empty, 0.0)


def decoder(decoder_type, channels=16, seed=0, **extra):
    torch.manual_seed(seed)
    cfg = EasyDict(NAME="BEVMAEDecoder", TYPE=decoder_type, NUM_PRED_POINTS=4, **extra)
    return BEVMAEDecoder(cfg, input_channels=channels).double()


def batch_norm_train(x, bn):
    """BatchNorm2d in training mode, by hand: biased batch variance over (B, H, W)."""
    mean = x.mean(dim=(0, 2, 3), keepdim=True)
    var = ((x - mean) ** 2).mean(dim=(0, 2, 3), keepdim=True)
    return (x - mean) / torch.sqrt(var + bn.eps) * bn.weight.view(1, -1, 1, 1) + bn.bias.view(1, -1, 1, 1)


def test_resblock_structure_and_function_differ_from_conv3x3():
    conv, res = decoder("conv3x3"), decoder("resblock")
    shapes = lambda m: {k: tuple(v.shape) for k, v in m.blocks.state_dict().items() if "num_batches" not in k}
    assert shapes(conv) == {"0.weight": (16, 16, 3, 3), **{f"1.{n}": (16,) for n in
                                                           ("weight", "bias", "running_mean", "running_var")}}
    assert shapes(res) == {**{f"conv{i}.weight": (16, 16, 3, 3) for i in (1, 2)},
                           **{f"bn{i}.{n}": (16,) for i in (1, 2) for n in ("weight", "bias", "running_mean",
                                                                            "running_var")}}
    bev = bev_map(1)
    for bn in (res.blocks.bn1, res.blocks.bn2):   # non-trivial affine parameters
        torch.nn.init.uniform_(bn.weight, 0.5, 1.5)
        torch.nn.init.uniform_(bn.bias, -0.3, 0.3)
    res.train()
    blk = res.blocks
    hidden = F.relu(batch_norm_train(F.conv2d(bev, blk.conv1.weight, padding=1), blk.bn1))
    want = F.relu(batch_norm_train(F.conv2d(hidden, blk.conv2.weight, padding=1), blk.bn2) + bev)
    torch.testing.assert_close(blk(bev), want)
    # the shortcut: a cell whose 5x5 neighbourhood is empty but itself is not, keeps its input where conv2 ≈ 0
    assert not torch.allclose(blk(bev), F.relu(batch_norm_train(F.conv2d(hidden, blk.conv2.weight, padding=1),
                                                                blk.bn2)))


def manual_window_attention(block, bev, b, wy, wx):
    """One window of the transformer block, from its parameters, with plain loops over heads: the window's
    valid cells only (no padding), pre-norm attention + MLP, each with a residual. Returns {(y, x): [C]}."""
    ws, heads = block.window_size, block.num_heads
    _, c, h, w = bev.shape
    cells = [(y, x) for y in range(wy * ws, min((wy + 1) * ws, h)) for x in range(wx * ws, min((wx + 1) * ws, w))]
    pos = torch.stack([block.pos_embed.weight[(y - wy * ws) * ws + (x - wx * ws)] for y, x in cells])
    tokens = torch.stack([bev[b, :, y, x] for y, x in cells]) + pos
    normed = F.layer_norm(tokens, (c,), block.norm1.weight, block.norm1.bias, block.norm1.eps)
    q, k, v = (normed @ block.qkv.weight.t() + block.qkv.bias).split(c, dim=1)
    d = c // heads
    out_heads = []
    for hd in range(heads):
        sl = slice(hd * d, (hd + 1) * d)
        scores = q[:, sl] @ k[:, sl].t() / math.sqrt(d)
        out_heads.append(torch.softmax(scores, dim=1) @ v[:, sl])
    x = tokens + torch.cat(out_heads, dim=1) @ block.proj.weight.t() + block.proj.bias
    normed = F.layer_norm(x, (c,), block.norm2.weight, block.norm2.bias, block.norm2.eps)
    lin1, lin2 = block.mlp[0], block.mlp[2]
    x = x + F.gelu(normed @ lin1.weight.t() + lin1.bias) @ lin2.weight.t() + lin2.bias
    return dict(zip(cells, x))


def test_transformer_block_equals_windowed_attention_by_hand():
    """6 x 9 cells in 4 x 4 windows: the last window row and column are partly padding, never attended to."""
    dec = decoder("transformer", WINDOW_SIZE=4, NUM_HEADS=2, MLP_RATIO=2.0)
    block = dec.blocks
    bev = bev_map(2)
    out = decoded_map(block, bev)
    assert out.shape == bev.shape
    for b in range(2):
        for wy in range(2):
            for wx in range(3):
                for (y, x), want in manual_window_attention(block, bev, b, wy, wx).items():
                    torch.testing.assert_close(out[b, :, y, x], want)


def test_transformer_decoder_sees_only_its_window():
    dec = decoder("transformer", WINDOW_SIZE=4, NUM_HEADS=2).eval()
    bev = bev_map(3)
    # (b, y, x) in windows (by window row, column): sample 0 (0, 0); sample 0 (0, 1); sample 1 (1, 2); sample 1 (0, 0)
    cells = torch.tensor([[0, 1, 1], [0, 2, 5], [1, 5, 8], [1, 0, 0]])
    run = lambda m: dec(dict(bev_mask_cells=cells, spatial_features=m))["bevmae_pred_points"]
    ref = run(bev)
    # a random change (a constant added to every channel would be removed by the LayerNorm)
    kick = 3.0 * torch.randn(16, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    # a cell of window (0, 0) of sample 0 changed: only the predictions of the masked cells in that window change
    changed = bev.clone()
    changed[0, :, 3, 2] += kick
    diff = (run(changed) - ref).abs().flatten(1).amax(1)
    assert diff[0] > 1e-3 and diff[3] == 0 and diff[1] == 0 and diff[2] == 0
    # the same cell of the other sample: only that sample's window (0, 0) cell
    changed = bev.clone()
    changed[1, :, 3, 3] += kick
    diff = (run(changed) - ref).abs().flatten(1).amax(1)
    assert diff[3] > 1e-3 and (diff[:3] == 0).all()
    # a cell right across the window border (x = 4 is window (0, 1)): window (0, 0) unchanged
    changed = bev.clone()
    changed[0, :, 1, 4] += kick
    diff = (run(changed) - ref).abs().flatten(1).amax(1)
    assert diff[1] > 1e-3 and diff[0] == 0 and diff[2] == 0 and diff[3] == 0


@pytest.mark.parametrize("decoder_type", ["conv3x3", "resblock", "transformer"])
def test_decoder_heads_read_the_decoded_map_at_the_masked_cells(decoder_type):
    extra = {"WINDOW_SIZE": 4, "NUM_HEADS": 2} if decoder_type == "transformer" else {}
    dec = decoder(decoder_type, **extra).eval()
    bev = bev_map(4)
    cells = torch.tensor([[0, 0, 0], [0, 5, 8], [1, 3, 4], [1, 2, 7]])
    out = dec(dict(bev_mask_cells=cells, spatial_features=bev))
    with torch.no_grad():
        decoded = decoded_map(dec.blocks, bev)
    feats = torch.stack([decoded[b, :, y, x] for b, y, x in cells.tolist()])
    torch.testing.assert_close(out["bevmae_pred_points"], dec.coord_head(feats).view(-1, 4, 3))
    torch.testing.assert_close(out["bevmae_pred_density"], dec.density_head(feats)[:, 0])


def test_sparse_conv3x3_equals_the_dense_conv_bn_and_gradients():
    """SPARSE: True computes the conv on the cells next to the encoder's sites only; outputs, BN statistics
    (batch and running) and the gradients of every parameter and of the map at every site equal the dense
    decoder's (the map's gradient at empty cells is not needed: sparse-to-dense discards it)."""
    from types import SimpleNamespace

    dense, sparse = decoder("conv3x3", seed=5), decoder("conv3x3", seed=5, SPARSE=True)
    torch.nn.init.uniform_(dense.blocks[1].weight, 0.5, 1.5)
    torch.nn.init.uniform_(dense.blocks[1].bias, -0.5, 0.5)
    sparse.load_state_dict(dense.state_dict())
    bev = bev_map(6, shape=(2, 16, 10, 12), empty_fraction=0.7)
    bev[0, :, :, 7:] = 0.0                                      # empty regions, as beyond a LiDAR's reach
    bev[1, :, 6:, :] = 0.0
    sites = torch.nonzero((bev != 0).any(1))                   # (b, y, x)
    sites = torch.cat([sites, torch.tensor([[0, 9, 11]])])     # a site whose features are all zero (ReLU)
    assert not bev[0, :, 9, 11].any()
    occupied = torch.zeros(2, 10, 12, dtype=torch.bool)
    occupied[sites[:, 0], sites[:, 1], sites[:, 2]] = True
    support = F.max_pool2d(occupied[:, None].double(), 3, 1, 1)[:, 0] > 0
    assert 0 < support.sum() < support.numel() * 0.8          # a real saving, and not trivially empty
    encoded = SimpleNamespace(indices=torch.cat([sites[:, :1], torch.randint(0, 2, (len(sites), 1)), sites[:, 1:]],
                                                dim=1).int())
    outside = torch.nonzero(~support)[:1]                       # also a cell whose conv is 0
    cells = torch.cat([sites[::2], sites[-1:], outside])
    for mode in ("train", "eval"):
        outs, grads = [], []
        for dec in (dense, sparse):
            getattr(dec, mode)()
            x = bev.clone().requires_grad_(True)
            out = dec(dict(bev_mask_cells=cells, spatial_features=x, encoded_spconv_tensor=encoded))
            loss = (out["bevmae_pred_points"] ** 2).sum() + out["bevmae_pred_density"].sum() + out["bevmae_zero"]
            loss.backward()
            outs.append((out["bevmae_pred_points"], out["bevmae_pred_density"]))
            at_sites = x.grad[sites[:, 0], :, sites[:, 1], sites[:, 2]]
            grads.append([at_sites] + [p.grad.clone() for p in dec.parameters()])
            dec.zero_grad()
        torch.testing.assert_close(outs[1], outs[0])
        for g_sparse, g_dense in zip(grads[1], grads[0]):
            torch.testing.assert_close(g_sparse, g_dense)
        for name in ("running_mean", "running_var", "num_batches_tracked"):
            torch.testing.assert_close(getattr(sparse.blocks[1], name), getattr(dense.blocks[1], name))
    assert int(dense.blocks[1].num_batches_tracked) == 1


def test_the_shipped_default_is_auto_and_runs_sparse_on_cpu(one_thread):
    cfg = make_tiny_cfg()
    assert validate_config(cfg).MODEL.DECODER.SPARSE == "auto"
    ds = ListDataset(cfg, random_scans(2, seed=3), training=True)
    seen = dict(batch_of(ds, [0, 1]))
    build_model(cfg, ds).train()(seen)
    assert "spatial_features" not in seen and "encoded_spconv_tensor" in seen


def test_sparse_conv3x3_model_step_equals_dense(one_thread):
    """The whole network on the tiny config, in float64: same loss and same gradients of every parameter with
    SPARSE on and off."""
    from pcdet_bevmae.engine.trainer import load_data_to_device

    cfg = make_tiny_cfg(ratio=0.5)
    ds = ListDataset(cfg, random_scans(2, k=20, seed=19), training=True)
    batch = load_data_to_device(collate_batch([ds[0], ds[1]]), "cpu", float_dtype=torch.float64)
    results = []
    for flag in (False, True):
        cfg.MODEL.DECODER.SPARSE = flag
        model = build_model(validate_config(cfg), ds).double().train()
        seen = dict(batch)
        ret, tb, _ = model(seen)
        assert ("spatial_features" in seen) != flag            # SPARSE reads the encoder output: no dense map
        ret["loss"].backward()
        results.append((ret["loss"].item(), {n: p.grad.clone() for n, p in model.named_parameters()}))
    assert results[1][0] == pytest.approx(results[0][0], rel=1e-12)
    for name, grad in results[0][1].items():
        torch.testing.assert_close(results[1][1][name], grad, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------------------------------------- loss switches

def tiny_ablation(name, **kwargs):
    """An ablation config's switches applied to the conftest's tiny config."""
    cfg = make_tiny_cfg(**kwargs)
    ablation = load_ablation(name)
    cfg.MODEL = ablation.MODEL
    mask = {s.NAME: s for s in ablation.DATA_CONFIG.DATA_PROCESSOR}["bev_mae_masking"]
    tiny_mask = {s.NAME: s for s in cfg.DATA_CONFIG.DATA_PROCESSOR}["bev_mae_masking"]
    for key, kwarg in (("COORD_TARGET", "coord_target"), ("DENSITY_TARGET", "density_target"),
                       ("MASK_RATIO", "ratio")):
        if kwarg not in kwargs:
            tiny_mask[key] = mask[key]
    return validate_config(cfg)


def smooth_l1(pred, target):
    d = (pred - target).abs().detach().numpy().astype(np.float64)
    return float(np.mean(np.where(d < 1, 0.5 * d ** 2, d - 0.5)))


def test_density_weight_zero_skips_the_term_and_its_head(one_thread):
    cfg = tiny_ablation("components_coord_normalized", ratio=0.5)
    ds = ListDataset(cfg, random_scans(2, k=20, seed=11), training=True)
    model = build_model(cfg, ds).train()
    assert model.bevmae_decoder.density_head is None and model.bevmae_decoder.coord_head is not None
    assert not any("density_head" in n for n, _ in model.named_parameters())
    batch = batch_of(ds, [0, 1])
    seen = {}
    model.bevmae_decoder.register_forward_hook(lambda m, i, o: seen.update(pred=o["bevmae_pred_points"]))
    ret, tb, _ = model(dict(batch))
    assert "bevmae_pred_density" not in seen and tb["loss_density"] == 0.0
    want = brute_chamfer(seen["pred"].detach().double(), batch["bev_mask_points"].double(),
                         batch["bev_mask_point_cell"].long()).item()
    assert ret["loss"].item() == pytest.approx(want, rel=1e-5)
    other = dict(batch)
    other["bev_mask_density"] = batch["bev_mask_density"] * 100 + 7     # the density target plays no part
    assert model(other)[0]["loss"].item() == pytest.approx(ret["loss"].item(), rel=1e-5)
    ret["loss"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    model.eval()
    with torch.no_grad():
        preds, _ = model(dict(batch))
    assert sorted(preds) == ["bev_mask_cells", "bevmae_pred_points"]


def test_coord_weight_zero_skips_the_term_and_its_head(one_thread):
    cfg = tiny_ablation("components_density", ratio=0.5)
    ds = ListDataset(cfg, random_scans(2, k=20, seed=12), training=True)
    model = build_model(cfg, ds).train()
    assert model.bevmae_decoder.coord_head is None
    batch = batch_of(ds, [0, 1])
    seen = {}
    model.bevmae_decoder.register_forward_hook(lambda m, i, o: seen.update(pred=o["bevmae_pred_density"]))
    ret, tb, _ = model(dict(batch))
    assert tb["loss_coord"] == 0.0
    assert ret["loss"].item() == pytest.approx(smooth_l1(seen["pred"], batch["bev_mask_density"]), rel=1e-6)
    other = dict(batch)
    other["bev_mask_points"] = batch["bev_mask_points"] + 3.0             # the coordinate targets play no part
    assert model(other)[0]["loss"].item() == pytest.approx(ret["loss"].item(), rel=1e-5)
    ret["loss"].backward()
    assert all(p.grad is not None for p in model.parameters())
    assert model.vfe.bevmae_token.weight.grad.abs().sum() > 0   # the encoder learns from density alone


def test_density_weight_zero_gradient_is_the_chamfer_terms_alone(one_thread):
    """W_DENSITY 0 against the full model with the same weights: every gradient is that of the full model's
    Chamfer term alone, so no gradient comes from (or goes to) a density head."""
    from pcdet_bevmae.models.losses import masked_chamfer

    both = tiny_ablation("components_full", ratio=0.5)
    coord_only = tiny_ablation("components_coord_normalized", ratio=0.5)
    ds = ListDataset(both, random_scans(2, k=20, seed=13), training=True)
    m_both, m_coord = build_model(both, ds).train(), build_model(coord_only, ds).train()
    m_coord.load_state_dict({k: v for k, v in m_both.state_dict().items() if "density_head" not in k})
    batch = batch_of(ds, [0, 1])
    out = dict(batch)
    for module in m_both.module_list:
        out = module(out)
    masked_chamfer(out["bevmae_pred_points"], batch["bev_mask_points"], batch["bev_mask_point_cell"]).backward()
    ret, _, _ = m_coord(dict(batch))
    ret["loss"].backward()
    grads_both = dict(m_both.named_parameters())
    assert grads_both["bevmae_decoder.density_head.weight"].grad is None
    for name, p in m_coord.named_parameters():
        torch.testing.assert_close(p.grad, grads_both[name].grad, rtol=1e-4, atol=1e-6)


def same_points(got, want, atol=1e-5):
    """Two [N, 3] point sets are equal up to float32 rounding (ordered by x; the points are distinct)."""
    got, want = np.asarray(got, np.float64).reshape(-1, 3), np.asarray(want, np.float64).reshape(-1, 3)
    assert got.shape == want.shape
    np.testing.assert_allclose(got[np.argsort(got[:, 0], kind="stable")],
                               want[np.argsort(want[:, 0], kind="stable")], atol=atol)


def test_absolute_targets_are_metres_and_normalized_are_cell_fractions(tiny_cfg, processor_for, process):
    from test_models import cell_scan

    rng = np.random.default_rng(21)
    points = cell_scan(rng, random_cells(rng, 12), points_per_cell=30)
    outs = {}
    for name in ("components_coord_absolute", "components_coord_normalized"):
        cfg = tiny_ablation(name, ratio=0.5)
        outs[name] = process(processor_for(cfg), points, key=(0, 0, 3))
    absolute, normalized = outs["components_coord_absolute"], outs["components_coord_normalized"]
    np.testing.assert_array_equal(absolute["bev_mask_cells"], normalized["bev_mask_cells"])   # same mask
    np.testing.assert_allclose(absolute["bev_mask_points"], normalized["bev_mask_points"] * [0.8, 0.8, 6.0],
                               rtol=1e-5, atol=1e-6)
    assert np.abs(absolute["bev_mask_points"][:, :2]).max() > 0.3      # metres: up to 0.4 m from the centre
    assert np.abs(normalized["bev_mask_points"]).max() <= 0.5
    # absolute offsets + cell centre give the original points back, cell by cell
    cells = absolute["bev_mask_cells"]
    centre = np.column_stack([(cells[:, 1] + 0.5) * 0.8, (cells[:, 0] + 0.5) * 0.8, np.full(len(cells), 1.0)])
    back = absolute["bev_mask_points"] + centre[absolute["bev_mask_point_cell"]]
    masked = {(int(y), int(x)) for y, x in cells}
    in_masked = np.array([(int(p[1] // 0.8), int(p[0] // 0.8)) in masked for p in points])
    same_points(back, points[in_masked, :3])


def test_num_points_density_target_is_the_point_count(processor_for, process):
    cfg = tiny_ablation("components_num_points", ratio=0.5)
    rng = np.random.default_rng(22)
    cells = random_cells(rng, 10)
    points = points_in_voxels(rng, random_voxels_in_cells(rng, cells, (1, 6)), per_voxel=(1, 9))
    out = process(processor_for(cfg), points, key=(0, 0, 1))
    count = defaultdict(int)
    for p in points:
        v = brute_voxel(p)
        count[(v[1] // 8, v[0] // 8)] += 1
    want = [count[(int(y), int(x))] for y, x in out["bev_mask_cells"]]
    np.testing.assert_array_equal(out["bev_mask_density"], np.array(want, dtype=np.float32))
    assert max(want) > 5   # counts beyond the per-voxel cap


@pytest.mark.parametrize("ratio", [0.5, 0.6, 0.7, 0.8])
def test_mask_ratio_configs_mask_that_fraction_of_cells(ratio, processor_for, process):
    cfg = tiny_ablation(f"mask_ratio_{int(ratio * 100)}")
    step = {s.NAME: s for s in cfg.DATA_CONFIG.DATA_PROCESSOR}["bev_mae_masking"]
    assert step.MASK_RATIO == ratio
    processor = processor_for(cfg)
    for k in (7, 25, 64):
        rng = np.random.default_rng(k)
        cells = random_cells(rng, k)
        out = process(processor, points_in_voxels(rng, random_voxels_in_cells(rng, cells)), key=(0, 0, k))
        assert len(out["bev_mask_cells"]) == expected_mask_count(ratio, k)


def test_no_token_config_drops_masked_voxels_from_the_encoder_input(one_thread):
    cfg = tiny_ablation("components_no_token", ratio=0.5)
    ds = ListDataset(cfg, random_scans(2, k=20, seed=14), training=True)
    model = build_model(cfg, ds).train()
    batch = batch_of(ds, [0, 1])
    visible = int((~batch["voxel_masked"]).sum())
    seen = {}
    model.backbone_3d.register_forward_pre_hook(lambda m, a: seen.update(n=a[0]["voxel_coords"].shape[0]))
    ret, _, _ = model(batch)
    assert seen["n"] == visible < len(batch["voxel_masked"])
    assert torch.isfinite(ret["loss"])


@pytest.mark.parametrize("name", ["decoder_resblock", "decoder_transformer", "components_full",
                                  "components_coord_absolute", "components_num_points"])
def test_bev_variant_runs_a_training_step(name, one_thread):
    cfg = tiny_ablation(name, ratio=0.6)
    ds = ListDataset(cfg, random_scans(2, k=24, seed=15), training=True)
    model = build_model(cfg, ds).train()
    seen = dict(batch_of(ds, [0, 1]))
    ret, tb, _ = model(seen)
    assert torch.isfinite(ret["loss"]) and ret["loss"].item() > 0
    # SPARSE auto: on the CPU the conv3x3 decoder skips the dense BEV map, the others (no sparse form) decode it
    assert ("spatial_features" in seen) == (cfg.MODEL.DECODER.TYPE != "conv3x3")
    ret["loss"].backward()
    for n, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), n
    assert model.backbone_3d.conv_input[0].weight.grad.abs().sum() > 0


# ---------------------------------------------------------------------------------------------- voxel masking

def hand_voxel_frame(seed, k=12):
    rng = np.random.default_rng(seed)
    voxels = random_voxels_in_cells(rng, random_cells(rng, k), (2, 8))
    return points_in_voxels(rng, voxels, per_voxel=(1, 9))


@pytest.mark.parametrize("coord_target", ["normalized", "isotropic", "absolute"])
def test_voxel_masking_step_by_brute_force(coord_target, processor_for, process):
    cfg = tiny_voxel_cfg(ratio=0.7, coord_target=coord_target)
    points = hand_voxel_frame(31)
    out = process(processor_for(cfg), points, key=(0, 0, 5))
    groups = defaultdict(list)
    for p in points:
        groups[brute_voxel(p)].append(p[:3].astype(np.float64))
    every = {(iz, iy, ix) for ix, iy, iz in groups}
    masked = [tuple(int(v) for v in row) for row in out["voxel_mask_coords"]]
    visible = [tuple(int(v) for v in row) for row in out["voxel_coords"]]
    assert len(masked) == len(set(masked)) == expected_mask_count(0.7, len(every))
    assert set(masked) | set(visible) == every and not set(masked) & set(visible)   # masked voxels left the input
    assert len(out["voxels"]) == len(out["voxel_num_points"]) == len(visible)
    for row, (iz, iy, ix) in enumerate(visible):     # the visible voxels keep their own points
        n = out["voxel_num_points"][row]
        assert n == min(len(groups[(ix, iy, iz)]), 5)
        stored = {tuple(np.round(p[:3].astype(np.float64), 4)) for p in out["voxels"][row, :n]}
        assert stored <= {tuple(np.round(p, 4)) for p in groups[(ix, iy, iz)]}
    scale = {"normalized": np.array(VOXEL), "isotropic": np.full(3, VOXEL[0]), "absolute": np.ones(3)}[coord_target]
    assert out["voxel_mask_points"].dtype == np.float32 and out["voxel_mask_point_voxel"].dtype == np.int32
    for m, (iz, iy, ix) in enumerate(masked):        # every point of a masked voxel, even beyond the cap
        centre = np.array(TINY_RANGE[:3]) + (np.array([ix, iy, iz]) + 0.5) * VOXEL
        want = [(p - centre) / scale for p in groups[(ix, iy, iz)]]
        same_points(out["voxel_mask_points"][out["voxel_mask_point_voxel"] == m], want)
    assert max(len(groups[(ix, iy, iz)]) for iz, iy, ix in masked) > 5
    if coord_target == "normalized":
        assert np.abs(out["voxel_mask_points"]).max() <= 0.5


def test_voxel_masking_is_seeded_and_collates_with_row_offsets(processor_for, process):
    processor = processor_for(tiny_voxel_cfg(ratio=0.5))
    frames = [hand_voxel_frame(s) for s in (41, 42)]
    a = process(processor, frames[0], key=(1, 2, 3))
    b = process(processor, frames[0], key=(1, 2, 3))
    c = process(processor, frames[0], key=(1, 2, 4))
    np.testing.assert_array_equal(a["voxel_mask_coords"], b["voxel_mask_coords"])
    assert not np.array_equal(a["voxel_mask_coords"], c["voxel_mask_coords"])
    samples = [a, process(processor, frames[1], key=(1, 2, 5))]
    batch = collate_batch(samples)
    n0 = len(samples[0]["voxel_mask_coords"])
    assert batch["voxel_mask_coords"].shape[1] == 4
    np.testing.assert_array_equal(batch["voxel_mask_coords"][:n0, 0], 0)
    np.testing.assert_array_equal(batch["voxel_mask_coords"][n0:, 0], 1)
    np.testing.assert_array_equal(batch["voxel_mask_point_voxel"],
                                  np.concatenate([samples[0]["voxel_mask_point_voxel"],
                                                  samples[1]["voxel_mask_point_voxel"] + n0]))
    np.testing.assert_array_equal(batch["voxel_mask_points"], np.concatenate([s["voxel_mask_points"]
                                                                              for s in samples]))


def test_voxel_mae_trains_a_step_and_predicts_at_the_masked_voxels(one_thread):
    cfg = tiny_voxel_cfg()
    ds = ListDataset(cfg, random_scans(2, k=20, seed=16, per_cell=60), training=True)
    model = build_model(cfg, ds).train()
    assert type(model).__name__ == "VoxelMAE" and not hasattr(model, "map_to_bev_module")
    assert not any(k.startswith("vfe.") for k in model.state_dict())
    batch = batch_of(ds, [0, 1])
    ret, tb, _ = model(dict(batch))
    preds = model.voxelmae_decoder(model.backbone_3d(model.vfe(dict(batch))))["voxelmae_pred_points"]
    assert preds.shape == (len(batch["voxel_mask_coords"]), 5, 3)
    want = brute_chamfer(preds.detach().double(), batch["voxel_mask_points"].double(),
                         batch["voxel_mask_point_voxel"].long()).item()
    assert ret["loss"].item() == pytest.approx(want, rel=1e-4)   # BN batch statistics: same batch, same values
    assert tb["num_masked_voxels"] == len(batch["voxel_mask_coords"])
    model.zero_grad()
    ret["loss"].backward()
    for n, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), n
        assert p.grad.abs().sum() > 0, n
    model.eval()
    with torch.no_grad():
        out, _ = model(dict(batch))
    assert out["voxelmae_pred_points"].shape == preds.shape
    torch.testing.assert_close(out["voxel_mask_coords"], batch["voxel_mask_coords"])


def test_voxel_mae_batch_without_masked_voxels_gives_zero_loss(one_thread):
    cfg = tiny_voxel_cfg()
    rng = np.random.default_rng(3)
    scans = [points_in_voxels(rng, [(10 + i, 10, 10)], per_voxel=(3, 3)) for i in range(2)]  # one voxel each
    ds = ListDataset(cfg, scans, training=True)
    batch = batch_of(ds, [0, 1])
    assert len(batch["voxel_mask_coords"]) == 0
    model = build_model(cfg, ds).train()
    ret, _, _ = model(batch)
    assert ret["loss"].item() == 0.0
    ret["loss"].backward()
    assert all(p.grad is not None and not p.grad.any() for p in model.parameters())


def test_voxel_decoder_reads_the_stride2_sites_covering_each_masked_voxel(one_thread):
    """Step 1 maps decoded stride-2 features onto the masked voxels: a masked voxel i changes when, and only
    when, a stride-2 site o with 2o - 1 <= i <= 2o + 1 (every axis) changes; with no such site it gets the
    constant relu(BN(0))."""
    import spconv.pytorch as spconv

    from pcdet_bevmae.models.voxel_mae import VoxelMAEDecoder

    torch.manual_seed(0)
    dec = VoxelMAEDecoder(EasyDict(NUM_PRED_POINTS=5), {"x_conv1": 8, "x_conv2": 8, "x_conv3": 8, "x_conv4": 8},
                          8).eval()
    with torch.no_grad():
        dec.masked_bn.running_mean.uniform_(-0.2, 0.2)
        dec.masked_bn.bias.uniform_(0.1, 0.3)
    fine = [41, 64, 64]
    coarse_sites = torch.tensor([[0, 5, 5, 5], [0, 5, 5, 7], [1, 3, 10, 2], [0, 20, 31, 31]], dtype=torch.int32)
    masked = torch.tensor([[0, 10, 10, 10], [0, 11, 11, 11], [0, 10, 10, 14], [1, 6, 20, 4], [0, 30, 50, 2],
                           [0, 9, 9, 9], [0, 40, 63, 63]], dtype=torch.int32)
    feats = torch.randn(len(coarse_sites), 8)

    def run(f):
        d2 = spconv.SparseConvTensor(f, coarse_sites, [21, 32, 32], 2)
        with torch.no_grad():
            return dec.masked_features(d2, masked, fine, 2)

    def covers(o, i):
        return o[0] == i[0] and all(2 * o[d] - 1 <= i[d] <= 2 * o[d] + 1 for d in (1, 2, 3))

    ref = run(feats)
    for s in range(len(coarse_sites)):
        changed = feats.clone()
        changed[s] += 1.0
        moved = (run(changed) - ref).abs().amax(1) > 1e-6
        want = torch.tensor([covers(coarse_sites[s].tolist(), m.tolist()) for m in masked])
        assert torch.equal(moved, want), (s, moved, want)
    bn = dec.masked_bn
    constant = torch.relu((0 - bn.running_mean) / torch.sqrt(bn.running_var + bn.eps) * bn.weight + bn.bias)
    uncovered = [r for r, m in enumerate(masked.tolist()) if not any(covers(o, m) for o in coarse_sites.tolist())]
    assert uncovered == [4]
    torch.testing.assert_close(ref[4], constant)


def test_voxel_decoder_union_conv_reads_the_visible_neighbours_at_full_resolution(one_thread):
    """Step 2, one 3x3x3 SubM over visible + masked sites: a masked voxel's output changes with the decoded
    feature of a visible voxel exactly when that voxel is among its 26 neighbours."""
    import spconv.pytorch as spconv

    from pcdet_bevmae.models.voxel_mae import VoxelMAEDecoder

    torch.manual_seed(1)
    dec = VoxelMAEDecoder(EasyDict(NUM_PRED_POINTS=5), {"x_conv1": 8, "x_conv2": 8, "x_conv3": 8, "x_conv4": 8},
                          8).eval()
    visible = torch.tensor([[0, 10, 10, 10], [0, 10, 10, 12], [0, 3, 3, 3], [1, 10, 10, 11]], dtype=torch.int32)
    masked = torch.tensor([[0, 10, 10, 11], [0, 11, 11, 11], [1, 9, 9, 10], [0, 30, 30, 30]], dtype=torch.int32)
    d1_feats = torch.randn(len(visible), 8)
    masked_feats = torch.randn(len(masked), 8)

    def run(f):
        d1 = spconv.SparseConvTensor(f, visible, [41, 64, 64], 2)
        with torch.no_grad():
            return dec.union_features(d1, masked, masked_feats)

    ref = run(d1_feats)
    for s in range(len(visible)):
        changed = d1_feats.clone()
        changed[s] += 1.0
        moved = (run(changed) - ref).abs().amax(1) > 1e-6
        v = visible[s].tolist()
        want = torch.tensor([m[0] == v[0] and max(abs(m[d] - v[d]) for d in (1, 2, 3)) <= 1 for m in masked.tolist()])
        assert torch.equal(moved, want), (s, moved, want)


def test_chamfer_pairs_equal_the_all_pairs_formula_with_an_empty_cell():
    """masked_chamfer evaluates only the nearest pairs; against the all-pairs formula (value and gradients),
    including a cell without target points, which contributes 0 both ways."""
    from pcdet_bevmae.models.losses import masked_chamfer

    gen = torch.Generator().manual_seed(5)
    pred = torch.rand(4, 6, 3, generator=gen, dtype=torch.float64).requires_grad_(True)
    gt = torch.rand(30, 3, generator=gen, dtype=torch.float64).requires_grad_(True)
    cell = torch.randint(0, 3, (30,), generator=gen)            # cell 3 holds no target point
    got = masked_chamfer(pred, gt, cell)
    sq = ((gt.unsqueeze(1) - pred[cell]) ** 2).sum(-1)           # [N, L], every pair
    per_cell = []
    for m in range(4):
        rows = sq[cell == m]
        per_cell.append(rows.min(1).values.mean() + rows.min(0).values.mean() if len(rows) else sq.sum() * 0)
    want = torch.stack(per_cell).mean()
    torch.testing.assert_close(got, want)
    g_got = torch.autograd.grad(got, (pred, gt))
    g_want = torch.autograd.grad(want, (pred, gt))
    for a, b in zip(g_got, g_want):
        torch.testing.assert_close(a, b)
