"""benchmarks/official_compare.py: its table and last line, with and without an "official" checkout (here a
tiny fake one written by the test, which exercises the harness: stubs, config alignment, CPU shim)."""
import importlib.util
import re
import textwrap
from pathlib import Path

import pytest
import torch

from conftest import run_python
from pcdet_bevmae.demo import write_folder

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "official_compare.py"
NUMBER = r"[0-9]+(?:\.[0-9]+)?"
LAST_LINE = re.compile(rf"^official_over_ours=(n/a|{NUMBER}) ours_over_encoder=(n/a|{NUMBER}) "
                       rf"official_over_encoder=(n/a|{NUMBER}) mem_official_over_ours=(n/a|{NUMBER})$")
ROW = re.compile(rf"^\| (\w+) step s \| (n/a|{NUMBER}) \| (n/a|{NUMBER}) \| (n/a|{NUMBER}) \| (\d+) \|$")


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Two small scans (a few thousand points each) on the Waymo grid."""
    folder = tmp_path_factory.mktemp("frames")
    write_folder(folder, num_frames=2, seed=0, fmt="npy", progress=False, num_beams=12, azimuth_steps=300)
    return folder


@pytest.fixture
def pinned_threads(monkeypatch, one_thread):
    """The harness pins the thread variables of this process (its children inherit them): put back afterwards."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        monkeypatch.setenv(var, "1")


def run_compare(frames, *extra):
    """The harness's parent in this process; each measured run is a process of its own, as always."""
    proc = run_python(SCRIPT, ["--points", frames, "--batch_size", "2", "--steps", "1", "--warmup", "0", "--rounds",
                               "1", "--threads", "1", "--device", "cpu", *extra], cwd=REPO)
    assert proc.returncode == 0, proc.output
    lines = proc.stdout.strip().splitlines()
    rows = {m.group(1): m.groups()[1:] for m in map(ROW.match, lines) if m}
    last = LAST_LINE.match(lines[-1])
    assert last, lines[-1]
    return proc.stdout, rows, last.groups()


def test_without_official_reports_ours_over_encoder(frames, pinned_threads):
    out, rows, (off_ours, ours_enc, off_enc, mem) = run_compare(frames)
    assert "git clone https://github.com/VDIGPKU/BEV-MAE" in out
    assert "| figure | median | min | max | n |" in out
    assert "threads pinned to 1" in out
    assert float(ours_enc) > 0
    assert (off_ours, off_enc, mem) == ("n/a", "n/a", "n/a")
    assert rows["official"] == ("n/a", "n/a", "n/a", "0")
    for kind in ("ours", "encoder"):
        med, lo, hi, n = rows[kind]
        assert n == "1" and float(lo) <= float(med) <= float(hi) and float(med) > 0


FAKE_FILES = {
    # a module-level import of a compiled op and of a third-party module that is not installed, as the fork has
    "pcdet/__init__.py": "",
    "pcdet/utils.py": """
        from .ops.iou3d_nms import iou3d_nms_utils  # noqa: F401
        import not_installed_module_for_official_compare  # noqa: F401
    """,
    "pcdet/config.py": """
        import yaml
        from easydict import EasyDict
        cfg = EasyDict()
        def cfg_from_yaml_file(path, config):
            with open(path) as f:
                new = yaml.safe_load(f)
            with open(new["DATA_CONFIG"].pop("_BASE_CONFIG_")) as f:  # relative to the working directory
                base = yaml.safe_load(f)
            base.update(new["DATA_CONFIG"])
            new["DATA_CONFIG"] = base
            config.update(EasyDict(new))
            return config
    """,
    "pcdet/datasets/__init__.py": "",
    "pcdet/datasets/dataset.py": """
        import numpy as np
        from .. import utils  # noqa: F401
        class _Encoder:
            num_point_features = 5
            def forward(self, d):
                d["use_lead_xyz"] = True
                return d
        class _Processor:
            def __init__(self, cfg, pcr):
                self.vox = [s for s in cfg.DATA_PROCESSOR if s.NAME == "transform_points_to_voxels"][0]
                self.pcr = np.array(pcr, dtype=np.float32)
            def forward(self, d):
                p = d["points"]
                coords = np.floor((p[:, :3] - self.pcr[:3]) / np.array(self.vox.VOXEL_SIZE)).astype(np.int32)
                coords, inverse = np.unique(coords[:, ::-1], axis=0, return_inverse=True)
                feats = np.zeros((len(coords), 5), np.float32)
                np.add.at(feats, inverse.reshape(-1), p[:, :5])
                d["voxel_features"], d["voxel_coords"] = feats, coords
                return d
        class DatasetTemplate:
            def __init__(self, dataset_cfg=None, class_names=None, training=True, root_path=None, logger=None):
                self.point_cloud_range = np.array(dataset_cfg.POINT_CLOUD_RANGE, dtype=np.float32)
                self.point_feature_encoder = _Encoder()
                self.data_processor = _Processor(dataset_cfg, dataset_cfg.POINT_CLOUD_RANGE)
            @staticmethod
            def collate_batch(samples):
                return {"voxel_features": np.concatenate([s["voxel_features"] for s in samples]),
                        "batch_size": len(samples)}
    """,
    "pcdet/models/__init__.py": """
        import torch
        class _Backbone(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.linear = torch.nn.Linear(5, 4)
                self.unshuffle = torch.nn.PixelUnshuffle(2)
        class _Model(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.backbone_3d = _Backbone()
            def forward(self, batch):
                x = self.backbone_3d.linear(batch["voxel_features"]).mean(0)
                grid = x.view(1, 4, 1, 1, 1).expand(2, 4, 4, 4, 1).permute(0, 4, 1, 2, 3)  # as spconv's dense()
                loss = self.backbone_3d.unshuffle(grid).square().mean()
                return {"loss": loss}, {"loss_fake": loss.item()}, {}
        def build_network(model_cfg, num_class, dataset):
            return _Model()
    """,
    "tools/train_utils/__init__.py": "",
    "tools/train_utils/optimization/__init__.py": """
        import torch
        def build_optimizer(model, optim_cfg):
            return torch.optim.Adam(model.parameters(), lr=optim_cfg.LR)
    """,
    "tools/cfgs/dataset_configs/fake_base.yaml": """
        POINT_CLOUD_RANGE: [-50.0, -50.0, -2, 50.0, 50.0, 4]
    """,
    "tools/cfgs/waymo_models/bevmae_waymo_voxel_20ep.yaml": """
        CLASS_NAMES: ['Vehicle']
        DATA_CONFIG:
            _BASE_CONFIG_: cfgs/dataset_configs/fake_base.yaml
            DATA_PROCESSOR:
                - NAME: transform_points_to_voxels
                  VOXEL_SIZE: [0.1, 0.1, 0.15]
                  MAX_POINTS_PER_VOXEL: 5
                  MAX_NUMBER_OF_VOXELS: {'train': 150000, 'test': 150000}
        MODEL:
            NAME: Fake
        OPTIMIZATION:
            LR: 0.001
            GRAD_NORM_CLIP: 10
    """,
}


def test_harness_runs_a_fake_official_checkout(frames, tmp_path, pinned_threads):
    src = tmp_path / "BEV-MAE"
    for rel, text in FAKE_FILES.items():
        path = src / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    out, rows, numbers = run_compare(frames, "--official_src", str(src))
    assert all(value != "n/a" and float(value) > 0 for value in numbers), numbers
    assert rows["official"][3] == "1"
    stubbed = next(line for line in out.splitlines() if line.startswith("official: stubbed modules:"))
    names = stubbed.split(":", 1)[1].replace(",", " ").split()
    assert "pcdet.ops.iou3d_nms" in names and "not_installed_module_for_official_compare" in names
    assert "pcdet" not in names and "pcdet.ops" not in names
    assert "backbone_3d.unshuffle: PixelUnshuffle on a 4-D view" in out
    assert "POINT_CLOUD_RANGE [-50.0, -50.0, -2, 50.0, 50.0, 4] -> [-75.2" in out


def test_cpu_unshuffle_shim_matches_the_definition():
    spec = importlib.util.spec_from_file_location("official_compare", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    holder = torch.nn.Module()
    holder.unshuffle = torch.nn.PixelUnshuffle(2)
    assert module.shim_unshuffle(holder)
    x = torch.randn(2, 6, 8, 3).permute(0, 3, 1, 2).unsqueeze(1)  # [2, 1, 3, 6, 8], not contiguous
    got = holder.unshuffle(x)
    # out[..., c*r*r + i*r + j, h, w] = in[..., c, h*r + i, w*r + j]
    want = x.reshape(2, 1, 3, 3, 2, 4, 2).permute(0, 1, 2, 4, 6, 3, 5).reshape(2, 1, 12, 3, 4)
    assert torch.equal(got, want)
