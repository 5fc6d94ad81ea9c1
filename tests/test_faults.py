"""Faults during real training runs: bad scans, NaN points, non-finite losses, a dead rank."""
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import copy_of, train_in_process
from processes import kill_group
from test_models import ListDataset

REPO = Path(__file__).resolve().parents[1]
CFG = REPO / "cfgs" / "demo" / "bevmae_demo.yaml"


def folder_args(out_dir, data, *extra, epochs=1, sets=()):
    """tools/train.py's arguments for a run on a folder of scans, 2 scans a step."""
    return ["--cfg_file", str(CFG), "--workers", "0", "--epochs", str(epochs), "--output_dir", str(out_dir),
            "--no_progress", "--batch_size", "2", *extra, "--set", "DATA_CONFIG.DATASET", "FolderDataset",
            "DATA_CONFIG.DATA_PATH", str(data), "DATA_CONFIG.SAMPLED_INTERVAL.train", "1",
            "DATA_CONFIG.POINT_CLOUD_RANGE", "[-12.8,-12.8,-2,12.8,12.8,4]", *sets]


def env():
    return dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1",
                PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")


def train(args, expect_ok=True):
    """tools/train.py with `args`, in this process; its log."""
    finished = train_in_process(args)
    assert (finished.returncode == 0) == expect_ok, finished.output[-4000:]
    return finished.output


@pytest.fixture
def scans(tmp_path, demo_scans):
    return copy_of(demo_scans(12), tmp_path / "scans")


def test_a_few_bad_scans_are_replaced_and_counted(tmp_path, scans):
    (scans / "000003.bin").write_bytes(b"\x00" * 13)  # not a multiple of 5 float32 columns
    points = np.fromfile(scans / "000005.bin", dtype=np.float32).reshape(-1, 5)
    points[:7, 0] = np.nan
    points[7:9, 2] = np.inf
    points.tofile(scans / "000005.bin")
    log = train(folder_args(tmp_path / "run", scans))
    assert "bad sample replaced" in log and "000003.bin" in log
    assert "bad samples 1," in log  # exactly one of the 12 scans
    dropped = int(re.search(r"NaN / inf points dropped (\d+)", log).group(1))
    assert dropped > 0 and dropped % 9 == 0  # 9 per read of that scan (a replacement may read it twice)


def test_too_many_bad_scans_stop_the_run_naming_them(tmp_path, scans):
    for name in ("000001.bin", "000004.bin"):
        (scans / name).write_bytes(b"")
    log = train(folder_args(tmp_path / "run", scans), expect_ok=False)
    assert "more than 10%" in log and "000001.bin" in log and "MAX_BAD_SAMPLE_FRACTION" in log


def test_non_finite_losses_skip_steps_then_stop(tmp_path, demo_scans):
    sets = ["OPTIMIZATION.OPTIMIZER", "sgd", "OPTIMIZATION.LR", "1e30", "OPTIMIZATION.GRAD_NORM_CLIP", str(10 ** 30)]
    log = train(folder_args(tmp_path / "run", demo_scans(12), "--batch_size", "1", sets=sets), expect_ok=False)
    assert "non-finite loss" in log and "step skipped" in log
    assert "5 non-finite losses in a row" in log


def test_a_dead_rank_ends_the_run_in_bounded_time(tmp_path, demo_scans):
    script = [str(REPO / "tools" / "scripts" / "dist_train.sh"), "2"]
    out = tmp_path / "run"
    proc = subprocess.Popen(script + folder_args(out, demo_scans(12), "--dist_timeout", "60", epochs=50),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env(), start_new_session=True)
    try:
        deadline = time.time() + 240
        while not (out / "ckpt" / "checkpoint_epoch_1.pth").exists():
            assert proc.poll() is None and time.time() < deadline, "training did not start"
            time.sleep(0.2)
        workers = [int(p) for p in subprocess.run(["pgrep", "-f", f"train.py.*--output_dir {out} "],
                                                  capture_output=True, text=True).stdout.split()]
        workers = [p for p in workers if p != proc.pid]
        assert len(workers) >= 2
        killed_at = time.time()
        os.kill(max(workers), signal.SIGKILL)
        proc.wait(timeout=120)
        assert proc.returncode != 0
        assert time.time() - killed_at < 120
    finally:
        kill_group(proc.pid)    # the launcher may be gone and a rank still asleep in its group


def test_total_batch_not_divisible_by_the_ranks_is_refused(tmp_path, demo_scans, monkeypatch):
    """Refused once the ranks are known: here the 2 ranks that torchrun's environment gives."""
    from pcdet_bevmae.engine import train_cli

    monkeypatch.setattr(train_cli, "init_distributed", lambda *args, **kwargs: (2, 0, 0))
    args = folder_args(tmp_path / "run", demo_scans(12), "--launcher", "pytorch")
    args[args.index("--batch_size") + 1] = "3"
    log = train(args, expect_ok=False)
    assert "--batch_size 3 is the total over 2 ranks and must be divisible by it" in log
    assert not (tmp_path / "run" / "ckpt").exists()


@pytest.mark.parametrize("workers", [0, 1])
def test_a_loader_that_fails_stops_training_with_one_line(workers, tmp_path):
    """A dataset error that is not a bad scan (here: raised by the reader of sample 1), in this process or in a
    worker: training stops at that iteration with one line naming the rank and the error, and no checkpoint."""
    import logging

    import torch

    from conftest import make_tiny_cfg
    from pcdet_bevmae.datasets import EpochDistributedSampler
    from pcdet_bevmae.datasets.dataset import collate_batch
    from pcdet_bevmae.engine.optimization import build_optimizer, build_scheduler
    from pcdet_bevmae.engine.trainer import TrainingError, train_model
    from test_models import build_model, random_scans

    cfg = make_tiny_cfg()
    dataset = FailingReader(cfg, random_scans(3, seed=2))
    sampler = EpochDistributedSampler(dataset, num_replicas=1, rank=0, shuffle=False)
    loader = torch.utils.data.DataLoader(dataset, batch_size=1, sampler=sampler, collate_fn=collate_batch,
                                         num_workers=workers)
    model = build_model(cfg, dataset)
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    scheduler, _ = build_scheduler(optimizer, len(loader), 1, -1, cfg.OPTIMIZATION)
    with pytest.raises(TrainingError) as err:
        train_model(model, optimizer, loader, sampler, scheduler, cfg.OPTIMIZATION, "cpu", 0, 1, 0, 0, None,
                    tmp_path, logging.getLogger("test"), show_bar=False)
    assert str(err.value) == ("epoch 0 iteration 1: the data loader failed on rank(s) [0]: "
                              "OSError: reader lost its connection at sample 1")
    assert int(model.global_step) == 1 and not list(tmp_path.glob("*.pth"))


class FailingReader(ListDataset):
    """Hand-made scans whose reader fails at sample 1 with an error that is not a bad scan."""

    def get_sample(self, index, context=None):
        if index == 1:
            raise OSError("reader lost its connection at sample 1")
        return super().get_sample(index, context)
