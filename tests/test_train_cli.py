"""End-to-end runs of tools/train.py on generated scans: output layout, checkpoints, resume, kill -9, DDP."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import pcdet_bevmae
from conftest import train_in_process
from processes import kill_at_first_checkpoint

REPO = Path(__file__).resolve().parents[1]
CFG = REPO / "cfgs" / "demo" / "bevmae_demo.yaml"
TINY = ["DATA_CONFIG.POINT_CLOUD_RANGE", "[-12.8,-12.8,-2,12.8,12.8,4]"]


def train_args(out_dir, data_root, *extra, epochs=2, extra_set=()):
    return ["--cfg_file", str(CFG), "--workers", "0", "--epochs", str(epochs), "--output_dir", str(out_dir),
            "--no_progress", *extra, "--set", "DATA_CONFIG.DATA_PATH", str(data_root), *TINY, *extra_set]


def train_cmd(out_dir, data_root, *extra, epochs=2, launcher=None, extra_set=()):
    cmd = [sys.executable, str(REPO / "tools" / "train.py")] if launcher is None else launcher
    return cmd + train_args(out_dir, data_root, *extra, epochs=epochs, extra_set=extra_set)


def run(cmd, **kwargs):
    """The command in a process of its own; its stdout and stderr."""
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600, **kwargs)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc.stdout + proc.stderr


def train(args, cwd=None):
    """tools/train.py with `args`, in this process; its stdout and stderr."""
    finished = train_in_process(args, cwd=cwd)
    assert finished.returncode == 0, finished.output[-6000:]
    return finished.output


def load(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def test_training_writes_openpcdet_checkpoints_and_resumes(tmp_path, waymo_root):
    out = tmp_path / "run"
    log = train(train_args(out, waymo_root, "--max_ckpt_save_num", "2", epochs=3))
    assert "loss at start" in log
    ckpts = sorted(p.name for p in (out / "ckpt").glob("*.pth"))
    assert ckpts == ["checkpoint_epoch_2.pth", "checkpoint_epoch_3.pth"]  # at most 2 kept
    state = load(out / "ckpt" / "checkpoint_epoch_3.pth")
    assert set(state) == {"epoch", "it", "model_state", "optimizer_state", "version", "config", "used_feature_list",
                          "encoder_class", "package_version"}
    # what made it: the resolved config (with --set applied) as a plain dict, its features, the encoder
    assert type(state["config"]) is dict and type(state["config"]["DATA_CONFIG"]) is dict
    assert state["config"]["DATA_CONFIG"]["POINT_CLOUD_RANGE"] == [-12.8, -12.8, -2, 12.8, 12.8, 4]
    assert state["config"]["DATA_CONFIG"]["DATA_PATH"] == str(waymo_root)
    assert state["used_feature_list"] == ["x", "y", "z", "intensity", "elongation"]
    assert state["encoder_class"] == "VoxelResBackBone8x" and state["package_version"] == pcdet_bevmae.__version__
    assert state["epoch"] == 3 and isinstance(state["it"], int) and state["it"] > 0
    assert all(t.device.type == "cpu" for t in state["model_state"].values())
    keys = state["model_state"].keys()
    assert sum(k.startswith("backbone_3d.") for k in keys) == 142
    assert {k.split(".")[0] for k in keys} == {"global_step", "vfe", "backbone_3d", "bevmae_decoder"}
    assert list((out / "tensorboard").iterdir()) and list(out.glob("train_*.log"))

    # The same command with more epochs resumes from the newest checkpoint.
    log = train(train_args(out, waymo_root, epochs=4))
    assert re.search(r"resumed from .*checkpoint_epoch_3\.pth \(epoch 3", log)
    assert load(out / "ckpt" / "checkpoint_epoch_4.pth")["it"] == state["it"] * 4 // 3


def test_bev_pictures_in_tensorboard_every_interval(tmp_path, waymo_root):
    """`--set OPTIMIZATION.BEV_PICTURE_INTERVAL 2` (a key the config does not write): a picture at every
    second iteration, read back from the event file."""
    from test_training_picture import image_events
    from pcdet_bevmae.viz.training_picture import TB_TAG

    out = tmp_path / "run"
    train(train_args(out, waymo_root, "--batch_size", "1", epochs=1,
                     extra_set=["OPTIMIZATION.BEV_PICTURE_INTERVAL", "2"]))
    iterations = load(out / "ckpt" / "checkpoint_epoch_1.pth")["it"]
    assert iterations >= 4
    got = [(step, tag, image.width) for step, tag, image in image_events(out / "tensorboard")]
    assert got == [(step, TB_TAG, 800) for step in range(2, iterations + 1, 2)]


def test_truncated_newest_checkpoint_is_skipped(tmp_path, waymo_root):
    out = tmp_path / "run"
    train(train_args(out, waymo_root, epochs=2))
    newest = out / "ckpt" / "checkpoint_epoch_2.pth"
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])
    log = train(train_args(out, waymo_root, epochs=2))
    assert "checkpoint_epoch_2.pth" in log and re.search(r"resumed from .*checkpoint_epoch_1\.pth", log)
    assert load(newest)["epoch"] == 2  # rewritten whole


def test_killed_run_resumes_with_the_same_command(tmp_path, waymo_root):
    out = tmp_path / "run"
    cmd = train_cmd(out, waymo_root, epochs=3)
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    kill_at_first_checkpoint(cmd, out, env)

    log = run(cmd)
    assert re.search(r"resumed from .*checkpoint_epoch_\d\.pth", log)
    epochs = sorted(int(p.stem.split("_")[-1]) for p in (out / "ckpt").glob("checkpoint_epoch_*.pth"))
    assert epochs[-1] == 3
    for path in (out / "ckpt").glob("*.pth"):
        load(path)
    assert not list((out / "ckpt").glob("*.tmp"))


def _params(path):
    return {k: v.double() for k, v in load(path)["model_state"].items()
            if v.is_floating_point() and "running_" not in k}


def test_two_rank_gloo_matches_one_process(tmp_path, waymo_root):
    """Two ranks with --sync_bn and a global batch of 2 take the same steps as one process with batch 2.

    Compared under SGD: Adam's first steps are +-lr whatever a gradient's size, so rounding-level differences
    of near-zero gradient elements would flip whole steps. In float32 the encoder's BatchNorms amplify rounding
    (the exactness of the synchronised statistics and gradients is checked in float64 in test_sync_bn.py), so
    the stated tolerance here is 10% of the step: |theta_ddp - theta_one| <= 0.1 |theta_one - theta_init|.
    """
    sgd = ["OPTIMIZATION.OPTIMIZER", "sgd", "OPTIMIZATION.LR", "0.05"]
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                str(29400 + os.getpid() % 500)]
    common = ["--batch_size", "2", "--fix_random_seed"]
    dist_log = run(train_cmd(tmp_path / "ddp", waymo_root, "--launcher", "pytorch", "--sync_bn", *common,
                             launcher=torchrun + [str(REPO / "tools" / "train.py")], epochs=1, extra_set=sgd))
    assert "largest parameter difference between the 2 ranks: 0" in dist_log
    train(train_args(tmp_path / "single", waymo_root, *common, epochs=1, extra_set=sgd))
    train(train_args(tmp_path / "init", waymo_root, *common, epochs=1,
                     extra_set=["OPTIMIZATION.OPTIMIZER", "sgd", "OPTIMIZATION.LR", "0.0"]))

    ddp, single, init = (_params(tmp_path / name / "ckpt" / "checkpoint_epoch_1.pth")
                         for name in ("ddp", "single", "init"))
    assert ddp.keys() == single.keys() == init.keys()
    flat = {name: torch.cat([d[k].reshape(-1) for k in sorted(d)]) for name, d in
            (("ddp", ddp), ("single", single), ("init", init))}
    step = (flat["single"] - flat["init"]).norm()
    assert step > 1e-3
    assert (flat["ddp"] - flat["single"]).norm() <= 0.1 * step
    token = [k for k in single if "bevmae_token" in k][0]
    assert (single[token] - init[token]).abs().max() > 0  # the token is trained in both
    assert (ddp[token] - init[token]).abs().max() > 0


def test_default_workers_never_exceed_the_cpu_count(monkeypatch):
    from pcdet_bevmae.engine import train_cli

    for cpus, want in ((2, 2), (1, 1), (16, 4), (None, 1)):
        monkeypatch.setattr(train_cli.os, "cpu_count", lambda cpus=cpus: cpus)
        assert train_cli.build_parser().parse_args(["--cfg_file", "x.yaml"]).workers == want


def test_outputs_land_under_the_project_roots_output_from_any_cwd(tmp_path, waymo_root):
    """As OpenPCDet: `cd tools && python train.py --cfg_file ../cfgs/...` writes to <project>/output/, not tools/."""
    import shutil

    project = tmp_path / "project"
    (project / "cfgs" / "demo").mkdir(parents=True)
    (project / "tools").mkdir()
    shutil.copytree(REPO / "cfgs" / "dataset_configs", project / "cfgs" / "dataset_configs")
    shutil.copy(CFG, project / "cfgs" / "demo" / "mine.yaml")
    args = ["--cfg_file", "../cfgs/demo/mine.yaml", "--workers", "0", "--epochs", "1", "--no_progress", "--extra_tag",
            "t", "--set", "DATA_CONFIG.DATA_PATH", str(waymo_root), *TINY]
    train(args, cwd=project / "tools")
    assert (project / "output" / "demo" / "mine" / "t" / "ckpt" / "checkpoint_epoch_1.pth").is_file()
    assert not (project / "tools" / "output").exists()
