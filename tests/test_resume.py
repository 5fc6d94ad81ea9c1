"""A resumed run is the uninterrupted one: 2 epochs straight against 1 epoch, kill -9, the same command again,
with a fixed seed and 0 or 2 DataLoader workers. Weights, optimizer state (its lr included) and the masks of
epoch 2 are bit-equal. With fp16 AMP the GradScaler's state is saved and restored."""
import json
import os
import subprocess

import pytest
import torch

from processes import kill_at_first_checkpoint
from test_train_cli import load, train, train_args, train_cmd
from train_hooks import hooks

BATCH = 2


def hooked_env(masks):
    return hooks.env(dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1"), record_masks=masks)


def mask_lines(path):
    return [json.loads(line) for line in open(f"{path}.0")]


def assert_same_state(got, want, where):
    if isinstance(want, torch.Tensor):
        assert isinstance(got, torch.Tensor) and got.dtype == want.dtype and torch.equal(got, want), where
    elif isinstance(want, dict):
        assert set(got) == set(want), where
        for key in want:
            assert_same_state(got[key], want[key], f"{where}[{key!r}]")
    elif isinstance(want, (list, tuple)):
        assert len(got) == len(want), where
        for i, (a, b) in enumerate(zip(got, want)):
            assert_same_state(a, b, f"{where}[{i}]")
    else:
        assert got == want, where


def kill_after_first_epoch(cmd, out, env):
    kill_at_first_checkpoint(cmd, out, env)
    (out / "ckpt" / "checkpoint_epoch_2.pth").unlink(missing_ok=True)  # killed late: resume from epoch 1 all the same


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_after_kill_equals_an_uninterrupted_run(workers, tmp_path, waymo_root, monkeypatch, one_thread):
    flags = ("--fix_random_seed", "--workers", str(workers), "--batch_size", str(BATCH))
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    hooks.record_masks_here(monkeypatch, tmp_path / "masks_straight")
    train(train_args(straight, waymo_root, *flags, epochs=2))   # the uninterrupted run, in this process
    cmd = train_cmd(resumed, waymo_root, *flags, epochs=2)
    kill_after_first_epoch(cmd, resumed, hooked_env(tmp_path / "masks_killed"))
    proc = subprocess.run(cmd, capture_output=True, text=True, env=hooked_env(tmp_path / "masks_resumed"),
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resumed from" in proc.stdout + proc.stderr and "checkpoint_epoch_1.pth" in proc.stdout + proc.stderr

    want, got = load(straight / "ckpt" / "checkpoint_epoch_2.pth"), load(resumed / "ckpt" / "checkpoint_epoch_2.pth")
    per_epoch = load(straight / "ckpt" / "checkpoint_epoch_1.pth")["it"]
    assert per_epoch >= 2 and got["epoch"] == want["epoch"] == 2 and got["it"] == want["it"] == 2 * per_epoch
    assert_same_state(got["model_state"], want["model_state"], "model_state")
    assert_same_state(got["optimizer_state"], want["optimizer_state"], "optimizer_state")
    assert [g["lr"] for g in got["optimizer_state"]["param_groups"]] == \
        [g["lr"] for g in want["optimizer_state"]["param_groups"]]
    lines = mask_lines(tmp_path / "masks_straight")
    epoch1, epoch2 = lines[:per_epoch], lines[per_epoch:]
    assert len(epoch2) == per_epoch and all(line["cells"] for line in epoch2)
    assert mask_lines(tmp_path / "masks_resumed") == epoch2
    assert epoch1 != epoch2  # epoch 2 draws its own masks


def test_the_grad_scaler_state_is_saved_and_restored(tmp_path, demo_scans):
    """fp16 AMP on the CPU (CUDA's path: autocast + GradScaler). The epoch-1 checkpoint holds the scaler's
    state; set to a scale and growth count the run cannot reach by itself, the resumed epoch continues from
    them: after its steps without overflow the count has grown by their number and the scale is unchanged.
    spconv's fp16 kernels are ~10-100x slower than fp32 on the CPU: 2 small scans, one step an epoch."""
    out = tmp_path / "run"
    scans = demo_scans(2, num_beams=2, azimuth_steps=64)
    amp = ("--use_amp", "--batch_size", str(BATCH))
    sets = ["OPTIMIZATION.AMP_DTYPE", "float16", "DATA_CONFIG.DATASET", "FolderDataset"]
    train(train_args(out, scans, *amp, epochs=1, extra_set=sets))
    path = out / "ckpt" / "checkpoint_epoch_1.pth"
    state = load(path)
    steps = state["it"]
    assert steps == 1 and set(state["scaler_state"]) >= {"scale", "_growth_tracker"}
    assert state["scaler_state"]["scale"] <= 2.0 ** 16
    state["scaler_state"].update(scale=4.0, _growth_tracker=100)
    torch.save(state, path)
    log = train(train_args(out, scans, *amp, epochs=2, extra_set=sets))
    assert "resumed from" in log
    scaler = load(out / "ckpt" / "checkpoint_epoch_2.pth")["scaler_state"]
    assert scaler["scale"] == 4.0 and scaler["_growth_tracker"] == 100 + steps
