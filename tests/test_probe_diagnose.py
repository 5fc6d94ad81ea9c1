"""The diagnosis' numbers against hand computations: re-estimated BatchNorm statistics, their comparison, the
per-class feature contrast."""
import numpy as np
import torch

from conftest import REPO
from pcdet_bevmae.probe.diagnose import class_contrast, compare_stats, reestimate, set_stats
from pcdet_bevmae.probe.targets import Targets
from test_probe import PROBE_RANGE, _demo_cfg, tiny_scenes  # noqa: F401  (fixture)

DEMO_CFG = str(REPO / "cfgs" / "demo" / "bevmae_demo.yaml")


class BatchBN(torch.nn.Module):
    """A module of the batch_dict convention: BatchNorm1d over batch['x'] [N, C]."""

    def __init__(self, channels):
        super().__init__()
        self.bn = torch.nn.BatchNorm1d(channels, dtype=torch.float64)

    def forward(self, batch):
        return {**batch, "x": self.bn(batch["x"])}


class Rows:
    def __init__(self, chunks):
        self.chunks = chunks

    def __len__(self):
        return len(self.chunks)

    def batch(self, idx):
        return {"x": torch.cat([self.chunks[i] for i in idx])}


def test_reestimate_is_the_cumulative_average_and_leaves_the_module_as_it_was():
    gen = torch.Generator().manual_seed(0)
    chunks = [torch.randn(n, 3, generator=gen, dtype=torch.float64) * 2 + 1 for n in (5, 7, 4, 6)]
    module = BatchBN(3)
    module.bn.running_mean.fill_(9.0)
    module.eval()
    (mean, var), = reestimate([module], Rows(chunks), batch_size=2)
    # momentum None: the plain average over batches of each batch's mean and unbiased variance
    batches = [torch.cat(chunks[0:2]), torch.cat(chunks[2:4])]
    want_mean = sum(b.mean(0) for b in batches) / 2
    want_var = sum(b.var(0, unbiased=True) for b in batches) / 2
    np.testing.assert_allclose(mean, want_mean, rtol=1e-12)
    np.testing.assert_allclose(var, want_var, rtol=1e-12)
    assert torch.all(module.bn.running_mean == 9.0) and not module.training and module.bn.momentum == 0.1
    set_stats([module], [(mean, var)])
    np.testing.assert_allclose(module.bn.running_var, want_var, rtol=1e-12)


def test_compare_stats_by_hand():
    ref = [(torch.tensor([0.0, 1.0], dtype=torch.float64), torch.tensor([4.0, 1.0], dtype=torch.float64))]
    other = [(torch.tensor([1.0, 0.0], dtype=torch.float64), torch.tensor([1.0, 3.0], dtype=torch.float64))]
    ((shift, var),) = compare_stats(ref, other, eps=0.0)
    assert shift == np.mean([1 / 2, 1 / 1])
    assert var == 0.25   # median of (1/4, 3): torch takes the lower middle of an even count


def test_class_contrast_by_hand():
    maps = torch.zeros(1, 2, 3, 3, dtype=torch.float64)
    maps[0, :, 0, 0] = torch.tensor([3.0, 4.0])       # RMS sqrt(12.5)
    maps[0, :, 1, 1] = torch.tensor([1.0, 1.0])       # RMS 1
    maps[0, :, 2, 2] = torch.tensor([0.0, 2.0])       # RMS sqrt(2)
    targets = [Targets(heatmap=np.zeros((2, 3, 3), np.float32), centers=np.array([[0, 0, 0], [1, 1, 1]]),
                       offsets=np.zeros((2, 2), np.float32), centers_xy=np.zeros((2, 2)))]
    occupied = (np.sqrt(12.5) + 1 + np.sqrt(2)) / 3
    (c0, n0), (c1, n1) = class_contrast(maps, targets, 2)
    assert (n0, n1) == (1, 1)
    np.testing.assert_allclose([c0, c1], [np.sqrt(12.5) / occupied, 1 / occupied], rtol=1e-12)


def test_diagnose_end_to_end_finds_a_shifted_statistic(tiny_scenes, tmp_path, one_thread):  # noqa: F811
    """A checkpoint whose first BatchNorm's running mean is moved by 50 (running var 1): the report's shift of that
    layer is 50 / sqrt(1 + eps) away from the re-estimated mean, for masked and unmasked frames alike."""
    from pcdet_bevmae.checkpoints.files import checkpoint_state, save_checkpoint
    from pcdet_bevmae.probe import cli, finetune

    from pcdet_bevmae.datasets.waymo import WaymoDataset

    cfg = _demo_cfg(tiny_scenes)

    model = finetune.build_probe_model(cfg, WaymoDataset(cfg.DATA_CONFIG, None, training=False,
                                                         root_path=str(tiny_scenes)), seed=5)
    bn = model.backbone_3d.conv_input[1]
    with torch.no_grad():
        bn.running_mean.fill_(50.0)
        bn.running_var.fill_(1.0)
    ckpt = tmp_path / "ckpt.pth"
    save_checkpoint(checkpoint_state(model), ckpt)
    report = cli.main(["--cfg_file", DEMO_CFG, "--data", str(tiny_scenes), "--ckpt", str(ckpt), "--diagnose",
                       "--json", str(tmp_path / "diag.json"), "--set", "DATA_CONFIG.POINT_CLOUD_RANGE",
                       str(PROBE_RANGE)])
    row = report["layers"].index("VoxelResBackBone8x.conv_input.1")
    for key in ("masked", "unmasked"):
        shift, _ = report[key][row]
        assert 45 < shift < 55, (key, shift)      # the re-estimated means are within a few units of 0
    assert set(report["contrast"]) == {"pretrained", "random"}
    assert all(len(v) == 3 for v in report["contrast"].values())
