"""Encoders (stock key tables), the token VFE, the BEVMAE network, and a tiny training run."""
import math
from collections import defaultdict

import numpy as np
import pytest
import torch
from easydict import EasyDict

from conftest import TINY_RANGE, decoded_map, logger_with_lines
from pcdet_bevmae.datasets.dataset import PretrainDataset, collate_batch
from pcdet_bevmae.engine.optimization import build_optimizer
from pcdet_bevmae.engine.trainer import load_data_to_device
from pcdet_bevmae.models import build_network
from pcdet_bevmae.models.encoders import VoxelBackBone8x, VoxelResBackBone8x
from pcdet_bevmae.models.map_to_bev import HeightCompression
from pcdet_bevmae.models.vfe import PointTokenVFE

# ---------------------------------------------------------------------------------------------- key tables
# Written from openpcdet-interface.md §4.2 / §4.3 (OpenPCDet's spconv_backbone.py, spconv 2.x KRSC layout
# [out, kD, kH, kW, in]). "C" is the number of input point features.
#   conv   : `<prefix>.weight` only
#   conv_b : `<prefix>.weight`, plus `<prefix>.bias` [out] when the block convs have biases (USE_BIAS unset/True)
#   bn     : BatchNorm1d(c): weight, bias, running_mean, running_var [c], num_batches_tracked []
C = "C"
RES_TABLE = [
    ("conv_input.0", "conv", (16, 3, 3, 3, C)),
    ("conv_input.1", "bn", 16),
    ("conv1.0.conv1", "conv_b", (16, 3, 3, 3, 16)),
    ("conv1.0.bn1", "bn", 16),
    ("conv1.0.conv2", "conv_b", (16, 3, 3, 3, 16)),
    ("conv1.0.bn2", "bn", 16),
    ("conv1.1.conv1", "conv_b", (16, 3, 3, 3, 16)),
    ("conv1.1.bn1", "bn", 16),
    ("conv1.1.conv2", "conv_b", (16, 3, 3, 3, 16)),
    ("conv1.1.bn2", "bn", 16),
    ("conv2.0.0", "conv", (32, 3, 3, 3, 16)),
    ("conv2.0.1", "bn", 32),
    ("conv2.1.conv1", "conv_b", (32, 3, 3, 3, 32)),
    ("conv2.1.bn1", "bn", 32),
    ("conv2.1.conv2", "conv_b", (32, 3, 3, 3, 32)),
    ("conv2.1.bn2", "bn", 32),
    ("conv2.2.conv1", "conv_b", (32, 3, 3, 3, 32)),
    ("conv2.2.bn1", "bn", 32),
    ("conv2.2.conv2", "conv_b", (32, 3, 3, 3, 32)),
    ("conv2.2.bn2", "bn", 32),
    ("conv3.0.0", "conv", (64, 3, 3, 3, 32)),
    ("conv3.0.1", "bn", 64),
    ("conv3.1.conv1", "conv_b", (64, 3, 3, 3, 64)),
    ("conv3.1.bn1", "bn", 64),
    ("conv3.1.conv2", "conv_b", (64, 3, 3, 3, 64)),
    ("conv3.1.bn2", "bn", 64),
    ("conv3.2.conv1", "conv_b", (64, 3, 3, 3, 64)),
    ("conv3.2.bn1", "bn", 64),
    ("conv3.2.conv2", "conv_b", (64, 3, 3, 3, 64)),
    ("conv3.2.bn2", "bn", 64),
    ("conv4.0.0", "conv", (128, 3, 3, 3, 64)),
    ("conv4.0.1", "bn", 128),
    ("conv4.1.conv1", "conv_b", (128, 3, 3, 3, 128)),
    ("conv4.1.bn1", "bn", 128),
    ("conv4.1.conv2", "conv_b", (128, 3, 3, 3, 128)),
    ("conv4.1.bn2", "bn", 128),
    ("conv4.2.conv1", "conv_b", (128, 3, 3, 3, 128)),
    ("conv4.2.bn1", "bn", 128),
    ("conv4.2.conv2", "conv_b", (128, 3, 3, 3, 128)),
    ("conv4.2.bn2", "bn", 128),
    ("conv_out.0", "conv", (128, 3, 1, 1, 128)),
    ("conv_out.1", "bn", 128),
]
PLAIN_TABLE = [
    ("conv_input.0", "conv", (16, 3, 3, 3, C)),
    ("conv_input.1", "bn", 16),
    ("conv1.0.0", "conv", (16, 3, 3, 3, 16)),
    ("conv1.0.1", "bn", 16),
    ("conv2.0.0", "conv", (32, 3, 3, 3, 16)),
    ("conv2.0.1", "bn", 32),
    ("conv2.1.0", "conv", (32, 3, 3, 3, 32)),
    ("conv2.1.1", "bn", 32),
    ("conv2.2.0", "conv", (32, 3, 3, 3, 32)),
    ("conv2.2.1", "bn", 32),
    ("conv3.0.0", "conv", (64, 3, 3, 3, 32)),
    ("conv3.0.1", "bn", 64),
    ("conv3.1.0", "conv", (64, 3, 3, 3, 64)),
    ("conv3.1.1", "bn", 64),
    ("conv3.2.0", "conv", (64, 3, 3, 3, 64)),
    ("conv3.2.1", "bn", 64),
    ("conv4.0.0", "conv", (64, 3, 3, 3, 64)),
    ("conv4.0.1", "bn", 64),
    ("conv4.1.0", "conv", (64, 3, 3, 3, 64)),
    ("conv4.1.1", "bn", 64),
    ("conv4.2.0", "conv", (64, 3, 3, 3, 64)),
    ("conv4.2.1", "bn", 64),
    ("conv_out.0", "conv", (128, 3, 1, 1, 64)),
    ("conv_out.1", "bn", 128),
]
# (encoder, model cfg, table, bias, keys, params) with C = 5, from the facts doc's verified counts.
LAYOUTS = {
    "res_bias": (VoxelResBackBone8x, {}, RES_TABLE, True, 142, 2_695_312),
    "res_nobias": (VoxelResBackBone8x, {"USE_BIAS": False}, RES_TABLE, False, 126, 2_694_352),
    "plain": (VoxelBackBone8x, {}, PLAIN_TABLE, False, 72, 712_304),
}


def expected_state(table, bias, channels):
    """{key: shape} and the number of parameters (running stats and counters are buffers, not parameters)."""
    keys, params = {}, 0
    for prefix, kind, spec in table:
        if kind == "bn":
            for name in ("weight", "bias", "running_mean", "running_var"):
                keys[f"{prefix}.{name}"] = (spec,)
            keys[f"{prefix}.num_batches_tracked"] = ()
            params += 2 * spec
            continue
        shape = tuple(channels if s == C else s for s in spec)
        keys[f"{prefix}.weight"] = shape
        params += math.prod(shape)
        if kind == "conv_b" and bias:
            keys[f"{prefix}.bias"] = (shape[0],)
            params += shape[0]
    return keys, params


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_table_self_check(layout):
    _, _, table, bias, n_keys, n_params = LAYOUTS[layout]
    keys, params = expected_state(table, bias, 5)
    assert (len(keys), params) == (n_keys, n_params)


@pytest.mark.parametrize("channels", [5, 3])
@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_encoder_state_dict_matches_stock_table(layout, channels):
    cls, model_cfg, table, bias, n_keys, n_params = LAYOUTS[layout]
    encoder = cls(EasyDict(model_cfg), input_channels=channels, grid_size=np.array([1504, 1504, 40]))
    state = encoder.state_dict()
    want, want_params = expected_state(table, bias, channels)
    assert {k: tuple(v.shape) for k, v in state.items()} == want
    assert sum(p.numel() for p in encoder.parameters()) == want_params
    if channels == 5:
        assert len(state) == n_keys and want_params == n_params
    for key, val in state.items():
        if key.endswith("num_batches_tracked"):
            assert val.dtype == torch.int64
    bns = [m for m in encoder.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    assert bns and all(m.eps == 1e-3 and m.momentum == 0.01 for m in bns)
    assert encoder.sparse_shape.tolist() == [41, 1504, 1504]


# ---------------------------------------------------------------------------------------------- helpers

class ListDataset(PretrainDataset):
    """Hand-made scans held in memory, through the real pre-training pipeline."""

    def __init__(self, cfg, scans, training=True):
        super().__init__(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=training, root_path=".")
        self.scans = scans

    def __len__(self):
        return len(self.scans)

    def get_sample(self, index, context=None):
        return {"points": self.scans[index].copy(), "frame_id": str(index)}


def cell_scan(rng, cells, points_per_cell=60, features=2):
    """Points spread over the given BEV cells (cell_y, cell_x) of the tiny range."""
    out = []
    for cy, cx in cells:
        xy = rng.uniform([cx * 0.8 + 0.01, cy * 0.8 + 0.01], [cx * 0.8 + 0.79, cy * 0.8 + 0.79],
                         size=(points_per_cell, 2))
        z = rng.uniform(-1.9, 3.9, size=(points_per_cell, 1))
        out.append(np.concatenate([xy, z, rng.uniform(0, 1, (points_per_cell, features))], axis=1))
    return np.concatenate(out).astype(np.float32)


def random_scans(n, k=20, seed=0, per_cell=60):
    rng = np.random.default_rng(seed)
    scans = []
    for _ in range(n):
        flat = rng.choice(64, size=k, replace=False)
        scans.append(cell_scan(rng, [(int(f) // 8, int(f) % 8) for f in flat], per_cell))
    return scans


def batch_of(dataset, indices):
    return load_data_to_device(collate_batch([dataset[i] for i in indices]), "cpu")


def brute_voxel_means(points):
    """{(ix, iy, iz): mean of the points' features} from raw points, float64 loops."""
    groups = defaultdict(list)
    for p in points.astype(np.float64):
        idx = tuple(int(math.floor((p[d] - TINY_RANGE[d]) / (0.1, 0.1, 0.15)[d])) for d in range(3))
        if all(0 <= idx[d] < (64, 64, 40)[d] for d in range(3)):
            groups[idx].append(p)
    return {k: np.mean(v, axis=0) for k, v in groups.items()}


# ---------------------------------------------------------------------------------------------- forward

@pytest.mark.parametrize("layout", ["res_bias", "plain"])
def test_encoder_forward_contract(layout, tiny_cfg, one_thread):
    cls, model_cfg, _, _, _, _ = LAYOUTS[layout]
    cfg = tiny_cfg()
    ds = ListDataset(cfg, random_scans(2, k=30), training=False)
    batch = batch_of(ds, [0, 1])
    batch["voxel_features"] = batch["voxels"].sum(1) / batch["voxel_num_points"].clamp_min(1)[:, None]
    encoder = cls(EasyDict(model_cfg), input_channels=5, grid_size=ds.grid_size)
    encoder.train()
    out = encoder(batch)
    x4_channels = 128 if cls is VoxelResBackBone8x else 64
    assert encoder.num_point_features == 128
    assert encoder.backbone_channels == {"x_conv1": 16, "x_conv2": 32, "x_conv3": 64, "x_conv4": x4_channels}
    assert out["encoded_spconv_tensor_stride"] == 8
    encoded = out["encoded_spconv_tensor"]
    assert list(encoded.spatial_shape) == [2, 8, 8] and encoded.features.shape[1] == 128
    assert encoded.batch_size == 2
    assert out["multi_scale_3d_strides"] == {"x_conv1": 1, "x_conv2": 2, "x_conv3": 4, "x_conv4": 8}
    feats = out["multi_scale_3d_features"]
    assert sorted(feats) == ["x_conv1", "x_conv2", "x_conv3", "x_conv4"]
    shapes = {"x_conv1": [41, 64, 64], "x_conv2": [21, 32, 32], "x_conv3": [11, 16, 16], "x_conv4": [5, 8, 8]}
    for name, tensor in feats.items():
        assert list(tensor.spatial_shape) == shapes[name]
        assert tensor.features.shape[1] == encoder.backbone_channels[name]
    # submanifold conv1 keeps exactly the input sites
    got = {tuple(r) for r in feats["x_conv1"].indices.tolist()}
    assert got == {tuple(r) for r in batch["voxel_coords"].int().tolist()}

    bev = HeightCompression(EasyDict(NAME="HeightCompression", NUM_BEV_FEATURES=256))(out)["spatial_features"]
    assert bev.shape == (2, 256, 8, 8)
    # channel c * D + d of the BEV map is channel c at height d of the encoder output (D = 2)
    b, d, y, x = encoded.indices[0].tolist()
    np.testing.assert_allclose(bev[b, [c * 2 + d for c in range(128)], y, x].detach().numpy(),
                               encoded.features[0].detach().numpy())


def test_token_replaces_exactly_the_masked_voxels(tiny_cfg):
    cfg = tiny_cfg(ratio=0.5, max_points=32)  # no voxel reaches the cap, so its mean is that of all its points
    scans = random_scans(2, k=16, seed=3, per_cell=80)
    ds = ListDataset(cfg, scans, training=False)
    samples = [ds[0], ds[1]]
    batch = load_data_to_device(collate_batch(samples), "cpu")
    assert batch["voxel_num_points"].max() < 32

    vfe = PointTokenVFE(EasyDict(NAME="PointTokenVFE", POINT_TOKEN=True), num_point_features=5)
    token = torch.tensor([1.5, -2.0, 3.25, -4.0, 5.0])
    with torch.no_grad():
        vfe.bevmae_token.weight.copy_(token)
    out = vfe(dict(batch))
    feats = out["voxel_features"].detach().numpy()
    masked = batch["voxel_masked"].numpy()
    assert 0 < masked.sum() < len(masked)
    torch.testing.assert_close(out["voxel_coords"], batch["voxel_coords"])
    means = [brute_voxel_means(scans[i]) for i in range(2)]
    for row, (b, iz, iy, ix) in enumerate(batch["voxel_coords"].tolist()):
        if masked[row]:
            np.testing.assert_array_equal(feats[row], token.numpy())
        else:
            np.testing.assert_allclose(feats[row], means[b][(ix, iy, iz)], rtol=1e-5, atol=1e-5)

    dropper = PointTokenVFE(EasyDict(NAME="PointTokenVFE", POINT_TOKEN=False), num_point_features=5)
    assert len(list(dropper.parameters())) == 0
    out = dropper(dict(batch))
    keep = ~masked
    coords = batch["voxel_coords"].numpy()
    assert out["voxel_coords"].shape[0] == out["voxel_features"].shape[0] == keep.sum()
    assert {tuple(r) for r in out["voxel_coords"].tolist()} == {tuple(r) for r in coords[keep].tolist()}
    for feat, (b, iz, iy, ix) in zip(out["voxel_features"].numpy(), out["voxel_coords"].tolist()):
        np.testing.assert_allclose(feat, means[b][(ix, iy, iz)], rtol=1e-5, atol=1e-5)


def build_model(cfg, dataset):
    torch.manual_seed(0)
    return build_network(cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)


def test_token_is_a_leaf_parameter_that_adam_onecycle_trains(tiny_cfg):
    cfg = tiny_cfg()
    ds = ListDataset(cfg, random_scans(1), training=False)
    model = build_model(cfg, ds)
    owners = [m for m in model.modules() if any(p is model.vfe.bevmae_token.weight
                                                   for p in m.parameters(recurse=False))]
    assert len(owners) == 1 and next(owners[0].children(), None) is None   # a leaf module
    assert model.vfe.bevmae_token.weight.shape == (5,) and not model.vfe.bevmae_token.weight.any()
    assert cfg.OPTIMIZATION.OPTIMIZER == "adam_onecycle"
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    in_groups = [p for g in optimizer.param_groups for p in g["params"]]
    assert any(p is model.vfe.bevmae_token.weight for p in optimizer.param_groups[0]["params"])
    assert len(in_groups) == len({id(p) for p in in_groups})          # no parameter twice
    assert {id(p) for p in in_groups} == {id(p) for p in model.parameters()}


def stock_backbone_keys(layout, channels=5):
    _, _, table, bias, _, _ = LAYOUTS[layout]
    return expected_state(table, bias, channels)[0]


@pytest.mark.parametrize("cfg_name,backbone,layout", [
    ("bevmae_pretrain", {}, "res_bias"),
    ("bevmae_pretrain_paper", {}, "res_bias"),
    ("bevmae_pretrain", {"USE_BIAS": False}, "res_nobias"),
    ("bevmae_pretrain_voxelnet", {}, "plain"),
])
def test_bevmae_state_dict_prefixes(cfg_name, backbone, layout, tiny_cfg):
    cfg = tiny_cfg(cfg_name)
    cfg.MODEL.BACKBONE_3D.update(backbone)
    ds = ListDataset(cfg, random_scans(1), training=False)
    state = build_model(cfg, ds).state_dict()
    assert state["global_step"].shape == (1,) and state["global_step"].dtype == torch.int64
    assert [k for k in state if k.startswith("vfe.")] == ["vfe.bevmae_token.weight"]
    assert state["vfe.bevmae_token.weight"].shape == (5,)
    others = [k for k in state if k != "global_step" and not k.startswith(("vfe.bevmae_token.", "backbone_3d.",
                                                                           "bevmae_decoder."))]
    assert others == []
    assert not any(k.startswith("map_to_bev") for k in state)
    backbone_state = {k[len("backbone_3d."):]: tuple(v.shape) for k, v in state.items() if k.startswith("backbone_3d.")}
    assert backbone_state == stock_backbone_keys(layout)
    # decoder: one 3x3 conv on the 256-channel BEV map + BN, then linear heads for 20 points and, when the density
    # term is on (the paper's recipe; not the shipped default), a density
    decoder = {k: tuple(v.shape) for k, v in state.items() if k.startswith("bevmae_decoder.")}
    assert (256, 256, 3, 3) in decoder.values() and (60, 256) in decoder.values()
    assert ((1, 256) in decoder.values()) == (cfg.MODEL.LOSS.W_DENSITY > 0)


def test_decoder_reads_the_masked_cells_of_the_bev_map(tiny_cfg, one_thread):
    """On a non-square grid whose side is not a multiple of 8 (65 x 48 voxels -> 9 x 6 cells), the BEV map has the
    masking's cell grid and each masked cell's predictions come from that cell's decoded feature."""
    pcr = [0.0, 0.0, -2.0, 6.5, 4.8, 4.0]
    cfg = tiny_cfg(pcr=pcr, ratio=0.5)
    cfg.MODEL.DECODER.SPARSE = False      # the dense map; the sparse form is checked against it in test_ablations
    rng = np.random.default_rng(8)
    scans = []
    for _ in range(2):
        n = 1500
        pts = np.column_stack([rng.uniform(0, 6.5, n), rng.uniform(0, 4.8, n), rng.uniform(-1.9, 3.9, n),
                               rng.uniform(0, 1, (n, 2))])
        scans.append(pts.astype(np.float32))
    ds = ListDataset(cfg, scans, training=False)
    assert ds.grid_size.tolist() == [65, 48, 40]
    model = build_model(cfg, ds)
    model.eval()
    batch = batch_of(ds, [0, 1])
    cells = batch["bev_mask_cells"].long()
    assert cells[:, 1].max() == 5 and cells[:, 2].max() == 8   # the partial last column is used
    with torch.no_grad():
        preds, _ = model(batch)
        bev = decoded_map(model.bevmae_decoder.blocks, batch["spatial_features"])
    assert batch["spatial_features"].shape == (2, 256, 6, 9)
    decoder = model.bevmae_decoder
    for row, (b, cy, cx) in enumerate(cells.tolist()):
        feature = bev[b, :, cy, cx]
        with torch.no_grad():
            want_points = decoder.coord_head(feature).view(20, 3)
            want_density = decoder.density_head(feature)[0]
        torch.testing.assert_close(preds["bevmae_pred_points"][row], want_points)
        torch.testing.assert_close(preds["bevmae_pred_density"][row], want_density)


def single_cell_scans(n, seed=0):
    rng = np.random.default_rng(seed)
    return [cell_scan(rng, [(int(rng.integers(8)), int(rng.integers(8)))], points_per_cell=100) for _ in range(n)]


def test_batch_without_masked_cells_gives_zero_loss_and_zero_grads(tiny_cfg, one_thread):
    cfg = tiny_cfg()
    ds = ListDataset(cfg, single_cell_scans(2), training=True)
    batch = batch_of(ds, [0, 1])
    assert len(batch["bev_mask_cells"]) == 0 and not batch["voxel_masked"].any()
    model = build_model(cfg, ds)
    model.train()
    ret, tb, _ = model(batch)
    loss = ret["loss"]
    assert torch.isfinite(loss) and loss.item() == 0.0
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all() and not p.grad.any(), name
    assert tb["num_masked_cells"] == 0


def test_point_token_false_runs_end_to_end(tiny_cfg, one_thread):
    cfg = tiny_cfg(ratio=0.5)
    cfg.MODEL.VFE.POINT_TOKEN = False
    ds = ListDataset(cfg, random_scans(2, k=20, seed=5), training=True)
    model = build_model(cfg, ds)
    assert not any(k.startswith("vfe.") for k in model.state_dict())
    model.train()
    ret, tb, _ = model(batch_of(ds, [0, 1]))
    assert torch.isfinite(ret["loss"]) and ret["loss"].item() > 0 and tb["num_masked_cells"] == 20


# ---------------------------------------------------------------------------------------------- training

def structured_scan(rng):
    """A ground patch and a few upright walls with random extents, in the symmetric tiny range."""
    parts = [np.column_stack([rng.uniform(-3.1, 3.1, 900), rng.uniform(-3.1, 3.1, 900),
                              rng.normal(-1.7, 0.03, 900)])]
    for _ in range(int(rng.integers(2, 5))):
        cx, cy = rng.uniform(-2.5, 2.5, 2)
        length, height, angle = rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.5), rng.uniform(0, np.pi)
        t, h = rng.uniform(-length / 2, length / 2, 300), rng.uniform(0, height, 300)
        parts.append(np.column_stack([cx + t * np.cos(angle), cy + t * np.sin(angle), -1.7 + h]))
    xyz = np.concatenate(parts)
    feats = np.column_stack([rng.uniform(0, 1, len(xyz)), rng.uniform(0, 0.2, len(xyz))])
    return np.concatenate([xyz, feats], axis=1).astype(np.float32)


def test_tiny_training_run_loss_falls_and_token_moves(tmp_path, tiny_cfg, one_thread):
    """A few dozen steps of the training loop (engine.trainer.train_model: schedule, forward, backward, clip,
    step) on the shipped config's structure: FolderDataset scans, shipped augmentations, the model,
    adam_onecycle + one-cycle."""
    from pcdet_bevmae.datasets import build_dataloader
    from pcdet_bevmae.engine.optimization import build_scheduler
    from pcdet_bevmae.engine.trainer import train_model
    from pcdet_bevmae.schema import validate_config

    rng = np.random.default_rng(0)
    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(8):
        np.save(scans / f"{i:02d}.npy", structured_scan(rng))
    cfg = tiny_cfg(pcr=[-3.2, -3.2, -2, 3.2, 3.2, 4], augment=True, shuffle=True)
    data = cfg.DATA_CONFIG
    data.DATASET, data.DATA_PATH = "FolderDataset", str(scans)
    data.SAMPLED_INTERVAL.train = 1
    cfg.OPTIMIZATION.LR = 0.003   # the demo config's rate, for a short schedule
    validate_config(cfg)

    dataset, loader, sampler = build_dataloader(data, cfg.CLASS_NAMES, batch_size=2, workers=0, training=True,
                                                seed=1)
    model = build_model(cfg, dataset)
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    epochs = 8
    scheduler, _ = build_scheduler(optimizer, total_iters_each_epoch=len(loader), total_epochs=epochs,
                                   last_epoch=-1, optim_cfg=cfg.OPTIMIZATION)
    token0 = model.vfe.bevmae_token.weight.detach().clone()
    masked_cells = []
    model.register_forward_hook(lambda module, args, out: masked_cells.append(out[1]["num_masked_cells"]))
    logger, _ = logger_with_lines("tiny_training_run")
    epoch_means, _, stats = train_model(model, optimizer, loader, sampler, scheduler, cfg.OPTIMIZATION, "cpu", 0,
                                        epochs, 0, 0, None, tmp_path, logger, ckpt_save_interval=epochs,
                                        show_bar=False, cfg=cfg)
    assert int(model.global_step) == stats["steps"] == epochs * len(loader) == 32
    assert len(masked_cells) == 32 and min(masked_cells) > 0
    assert len(epoch_means) == epochs and all(math.isfinite(m) for m in epoch_means)
    assert epoch_means[-1] < 0.4 * epoch_means[0], epoch_means
    assert not token0.any() and model.vfe.bevmae_token.weight.abs().max() > 1e-3
