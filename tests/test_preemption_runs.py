"""Runs of tools/train.py stopped inside an epoch and resumed, against a run that was not stopped (fixed seed):
weights, optimizer state, lr and the masks of the resumed iterations are bit-equal (docs/preemption.md).

- one rank, 0 and 2 DataLoader workers: --ckpt_save_iters, kill -9 right after a mid-epoch checkpoint, the same
  command again;
- two gloo ranks (tools/scripts/dist_train.sh): SIGTERM from outside to one rank and its DataLoader workers in
  the middle of an epoch; both ranks stop after the same step, one checkpoint, exit 75; the same command again;
- torchrun --max-restarts 1: one worker killed with SIGKILL inside an epoch; torchrun restarts the ranks and they
  resume from the mid-epoch checkpoint.
"""
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from processes import act_when, kill_when_written, rank_processes, run_group
from test_resume import assert_same_state, mask_lines
from test_train_cli import load, train, train_args, train_cmd
from train_hooks import hooks

REPO = Path(__file__).resolve().parents[1]
CFG = REPO / "cfgs" / "demo" / "bevmae_demo.yaml"
NUM_SCANS = 8               # two ranks, one scan each a step: 4 iterations an epoch


def hooked_env(masks=None, kill=None):
    base = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1",
                PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    return hooks.env(base, record_masks=masks, kill=kill)


def assert_same_run(got_path, want_path):
    got, want = load(got_path), load(want_path)
    assert (got["epoch"], got["it"]) == (want["epoch"], want["it"])
    assert_same_state(got["model_state"], want["model_state"], "model_state")
    assert_same_state(got["optimizer_state"], want["optimizer_state"], "optimizer_state")
    assert [g["lr"] for g in got["optimizer_state"]["param_groups"]] == \
        [g["lr"] for g in want["optimizer_state"]["param_groups"]]


@pytest.mark.parametrize("workers", [0, 2])
def test_kill_after_a_mid_epoch_checkpoint_resumes_the_epoch_exactly(workers, tmp_path, waymo_root, monkeypatch,
                                                                    one_thread):
    """4 iterations an epoch, 2 epochs, a checkpoint every 3 iterations: checkpoint_iter_3 (replaced by the
    epoch-1 file at iteration 4), checkpoint_iter_6 (epoch 2, iteration 2). Killed there, then resumed."""
    flags = ("--fix_random_seed", "--workers", str(workers), "--batch_size", "1", "--ckpt_save_iters", "3")
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    hooks.record_masks_here(monkeypatch, tmp_path / "masks_straight")
    train(train_args(straight, waymo_root, *flags, epochs=2))   # the uninterrupted run, in this process
    assert sorted(p.name for p in (straight / "ckpt").iterdir()) == ["checkpoint_epoch_1.pth", "checkpoint_epoch_2.pth"]

    cmd = train_cmd(stopped, waymo_root, *flags, epochs=2)
    kill_when_written(cmd, stopped / "ckpt" / "checkpoint_iter_6.pth", hooked_env(tmp_path / "masks_killed"))
    for late in ("checkpoint_epoch_2.pth", "checkpoint_iter_9.pth"):   # killed late: resume from 6 all the same
        (stopped / "ckpt" / late).unlink(missing_ok=True)
    assert sorted(p.name for p in (stopped / "ckpt").glob("*.pth")) == ["checkpoint_epoch_1.pth",
                                                                         "checkpoint_iter_6.pth"]
    mid = load(stopped / "ckpt" / "checkpoint_iter_6.pth")
    assert (mid["epoch"], mid["it"], mid["resume_state"]["epoch_iter"]) == (1, 6, 2)

    proc = subprocess.run(cmd, capture_output=True, text=True, env=hooked_env(tmp_path / "masks_resumed"),
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    log = proc.stdout + proc.stderr
    assert re.search(r"resumed from .*checkpoint_iter_6\.pth \(epoch 1, iteration 6, 2 iterations into epoch 2\)",
                     log), log[-3000:]
    assert_same_run(stopped / "ckpt" / "checkpoint_epoch_2.pth", straight / "ckpt" / "checkpoint_epoch_2.pth")
    want = mask_lines(tmp_path / "masks_straight")
    assert len(want) == 8 and mask_lines(tmp_path / "masks_resumed") == want[6:]
    assert not list((stopped / "ckpt").glob("checkpoint_iter_*.pth"))     # superseded by the epoch-2 file


@pytest.fixture(scope="module")
def scans(demo_scans):
    return demo_scans(NUM_SCANS)


def dist_args(out_dir, data, workers=0, *extra):
    return ["--cfg_file", str(CFG), "--workers", str(workers), "--epochs", "2", "--output_dir", str(out_dir),
            "--no_progress", "--batch_size", "2", "--fix_random_seed", "--dist_timeout", "120", *extra,
            "--set", "DATA_CONFIG.DATASET", "FolderDataset", "DATA_CONFIG.DATA_PATH", str(data),
            "DATA_CONFIG.SAMPLED_INTERVAL.train", "1", "DATA_CONFIG.POINT_CLOUD_RANGE", "[-12.8,-12.8,-2,12.8,12.8,4]"]


def dist_cmd(out_dir, data, workers=0):
    return [str(REPO / "tools" / "scripts" / "dist_train.sh"), "2", *dist_args(out_dir, data, workers)]


@pytest.fixture(scope="module")
def two_rank_reference(tmp_path_factory, scans):
    """Two gloo ranks, 2 epochs of 4 iterations, not stopped: the final checkpoint and each rank's masks."""
    root = tmp_path_factory.mktemp("reference")
    proc = run_group(dist_cmd(root / "run", scans), hooked_env(root / "masks"), timeout=300)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    masks = [mask_lines(root / "masks") if rank == 0 else [json.loads(line) for line in open(root / f"masks.{rank}")]
             for rank in range(2)]
    assert [len(m) for m in masks] == [8, 8]
    return root / "run" / "ckpt" / "checkpoint_epoch_2.pth", masks


def test_sigterm_to_one_rank_stops_both_with_one_checkpoint_and_the_resume_is_exact(tmp_path, scans,
                                                                                   two_rank_reference):
    """SIGTERM to rank 1 and to its DataLoader workers (as slurm signals every process of a task) once it has
    started iteration 5 (epoch 2): rank 1 finishes its step, both ranks agree, rank 0 writes one checkpoint, both
    exit 75 well inside the collective timeout. The same command resumes it; 2 workers here, 0 in the reference."""
    reference, reference_masks = two_rank_reference
    out = tmp_path / "run"
    rank1_masks = Path(f"{tmp_path / 'masks'}.1")
    signalled = {}

    def ready():
        return rank1_masks.exists() and len(rank1_masks.read_text().splitlines()) >= 5

    def act():
        rank, workers = rank_processes(str(out))[1]
        signalled.update(rank=rank, workers=workers)
        for pid in [rank] + workers:
            os.kill(pid, signal.SIGTERM)
    code, log, seconds = act_when(dist_cmd(out, scans, workers=2), hooked_env(tmp_path / "masks"),
                                  tmp_path / "log.txt", ready, act, timeout=300)
    assert code != 0 and len(signalled["workers"]) == 2, log[-4000:]
    assert seconds < 60, log[-4000:]                     # --dist_timeout is 120 s
    stops = re.findall(r"stopped for a restart after iteration (\d+) \(epoch 2\), on a stop signal to rank\(s\) "
                       r"\[1\]; checkpoint (\S+checkpoint_iter_(\d+)\.pth); exit 75", log)
    assert len(stops) == 1, log[-4000:]                  # said once, on rank 0
    it = int(stops[0][0])
    assert 5 <= it <= 7 and stops[0][2] == str(it)
    assert log.count("exitcode  : 75") == 2 or log.count("exitcode: 75") == 2, log[-3000:]   # torchrun's summary
    written = sorted(p.name for p in (out / "ckpt").glob("*.pth"))
    assert written == ["checkpoint_epoch_1.pth", f"checkpoint_iter_{it}.pth"]
    assert len(re.findall(r"saved \S+checkpoint_iter_", log)) == 1

    proc = run_group(dist_cmd(out, scans, workers=2), hooked_env(tmp_path / "resumed"), timeout=300)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    assert f"checkpoint_iter_{it}.pth (epoch 1, iteration {it}" in proc.stdout + proc.stderr
    assert_same_run(out / "ckpt" / "checkpoint_epoch_2.pth", reference)
    for rank in range(2):
        lines = [json.loads(line) for line in open(f"{tmp_path / 'resumed'}.{rank}")]
        assert lines == reference_masks[rank][it:]


def test_torchrun_restarts_a_killed_worker_from_the_mid_epoch_checkpoint(tmp_path, scans, two_rank_reference):
    """torchrun --max-restarts 1, a checkpoint every 2 iterations; rank 1 kills itself with SIGKILL in iteration
    7 (epoch 2, after checkpoint_iter_6). torchrun ends rank 0 and starts both again; they resume from
    checkpoint_iter_6 and the run ends as the reference does."""
    reference, reference_masks = two_rank_reference
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "--max-restarts", "1", str(REPO / "tools" / "train.py"), "--launcher", "pytorch",
           *dist_args(out, scans, 0, "--ckpt_save_iters", "2")]
    # as docs/preemption.md says: otherwise the restarted ranks may read the first attempt's gloo addresses from
    # the rendezvous store torchrun shares with them (pytorch/pytorch#135712; half the restarts failed here)
    env = dict(hooked_env(tmp_path / "masks", kill="1:6"), TORCH_DISABLE_SHARE_RDZV_TCP_STORE="1")
    proc = run_group(cmd, env, timeout=400)
    log = proc.stdout + proc.stderr
    (tmp_path / "log.txt").write_text(log)
    assert proc.returncode == 0, log[-4000:]
    assert re.search(r"resumed from \S+checkpoint_iter_6\.pth \(epoch 1, iteration 6, 2 iterations into epoch 2\)",
                     log), log[-4000:]
    assert log.count("**********************Start logging") == 2        # the first attempt and the restart
    assert_same_run(out / "ckpt" / "checkpoint_epoch_2.pth", reference)
    for rank in range(2):
        lines = [json.loads(line) for line in open(f"{tmp_path / 'masks'}.{rank}")]
        assert lines[-2:] == reference_masks[rank][6:]           # the restart's iterations 7 and 8
