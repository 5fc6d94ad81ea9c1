"""Decisions every rank takes together, with two real gloo ranks launched by tools/scripts/dist_train.sh.

A non-finite loss on one rank, or one rank's bad data, must not leave the other rank waiting in a collective:
before, rank 1 skipping a step while rank 0 entered the gradient all-reduce hung the job."""
import os
import re
import sys
import time
from pathlib import Path

import pytest
import torch

from processes import run_group
from train_hooks import hooks

REPO = Path(__file__).resolve().parents[1]
CFG = REPO / "cfgs" / "demo" / "bevmae_demo.yaml"
SEED = 666          # train.py's default --seed, which seeds the DistributedSampler's shuffle
NUM_SCANS = 12


def dist_cmd(out_dir, data, epochs=1):
    return [str(REPO / "tools" / "scripts" / "dist_train.sh"), "2", "--cfg_file", str(CFG), "--workers", "0",
            "--epochs", str(epochs), "--output_dir", str(out_dir), "--no_progress", "--batch_size", "2",
            "--dist_timeout", "60", "--set", "DATA_CONFIG.DATASET", "FolderDataset", "DATA_CONFIG.DATA_PATH",
            str(data), "DATA_CONFIG.SAMPLED_INTERVAL.train", "1", "DATA_CONFIG.POINT_CLOUD_RANGE",
            "[-12.8,-12.8,-2,12.8,12.8,4]"]


def launch(cmd, inject=None, timeout=240):
    env = hooks.env(dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1",
                         PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}"), nan_loss=inject)
    start = time.time()
    proc = run_group(cmd, env, timeout)
    return proc.returncode, proc.stdout + proc.stderr, time.time() - start


@pytest.fixture(scope="module")
def scans(demo_scans):
    return demo_scans(NUM_SCANS)


def test_nan_on_one_rank_skips_that_iteration_on_both(tmp_path, scans):
    code, log, _ = launch(dist_cmd(tmp_path / "run", scans), inject="1:2")
    assert code == 0, log[-4000:]
    assert "epoch 0 iteration 2: non-finite loss on rank(s) [1], step skipped on every rank" in log
    assert "iterations skipped for a non-finite loss: [2]" in log
    # 6 iterations per rank, one skipped on both; the replicas stayed identical.
    assert "optimizer steps per rank: [5, 5]" in log
    assert re.search(r"largest parameter difference between the 2 ranks: 0;", log), log[-2000:]
    state = torch.load(tmp_path / "run" / "ckpt" / "checkpoint_epoch_1.pth", weights_only=True)
    assert state["it"] == 6 and int(state["model_state"]["global_step"]) == 5


def test_non_finite_losses_in_a_row_on_one_rank_stop_both(tmp_path, scans):
    code, log, seconds = launch(dist_cmd(tmp_path / "run", scans, epochs=3), inject="1:0,1:1,1:2,1:3,1:4")
    assert code != 0
    assert "training stopped: 5 non-finite losses in a row" in log, log[-4000:]
    assert log.count("training stopped") == 1          # said once, on rank 0
    assert seconds < 120


def test_one_ranks_bad_data_stops_both_ranks(tmp_path, scans):
    # The scans rank 1 reads in epoch 0 (DistributedSampler: a seeded permutation, every second index).
    order = torch.randperm(NUM_SCANS, generator=torch.Generator().manual_seed(SEED)).tolist()
    files = sorted(scans.iterdir())
    data = tmp_path / "scans"
    data.mkdir()
    for index, path in enumerate(files):
        (data / path.name).write_bytes(b"" if index in order[1::2][:2] else path.read_bytes())
    code, log, seconds = launch(dist_cmd(tmp_path / "run", data, epochs=3))
    assert code != 0
    # counted over both ranks (each reads 6 of the 12 scans), stopped on both, said once
    assert re.search(r"training stopped: epoch 0: \d+ of 12 samples were bad \(more than 10%\)", log), log[-4000:]
    assert log.count("training stopped") == 1
    assert seconds < 60 + 30       # well inside one collective timeout, start-up included
    assert not (tmp_path / "run" / "ckpt" / "checkpoint_epoch_1.pth").exists()
