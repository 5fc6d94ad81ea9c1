"""tools/finetune.py without OpenPCDet: what it says for a detector config, a pre-training config and a broken
one, and the command line the hand-off gives OpenPCDet's train.py for --batch_size and --dist_timeout (the
hand-off itself, with OpenPCDet, is in test_openpcdet_bridge.py)."""
from pathlib import Path

import pytest
from easydict import EasyDict

from conftest import run_python
from pcdet_bevmae.openpcdet import bridge as openpcdet
from pcdet_bevmae.openpcdet import train as openpcdet_train

REPO = Path(__file__).resolve().parents[1]
FINETUNE = REPO / "tools" / "finetune.py"
HAVE_PCDET = openpcdet.pcdet_importable()


def detector_cfg(tmp_path):
    path = tmp_path / "centerpoint.yaml"
    path.write_text("CLASS_NAMES: [Vehicle]\nMODEL:\n  NAME: CenterPoint\n")
    return path


def run_finetune(*argv):
    """`python tools/finetune.py *argv`, in this process."""
    return run_python(FINETUNE, argv)


@pytest.mark.skipif(HAVE_PCDET, reason="OpenPCDet is importable here")
def test_a_detector_config_without_openpcdet_says_how_to_install(tmp_path):
    cfg_file = detector_cfg(tmp_path)
    proc = run_finetune("--cfg_file", cfg_file, "--pretrained_model", "bevmae.pth", "--epochs", "3")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    message = proc.stderr.strip()
    assert message.startswith(f"{cfg_file}: MODEL.NAME 'CenterPoint' is a detector config. Fine-tuning needs "
                              "OpenPCDet")
    assert "github.com/open-mmlab/OpenPCDet" in message and "setup.py develop" in message
    assert "python tools/finetune.py --cfg_file" in message
    # in-process, the same SystemExit (tools/train.py hands a detector config over through it too)
    with pytest.raises(SystemExit, match="is a detector config. Fine-tuning needs OpenPCDet"):
        openpcdet_train.main(["--cfg_file", str(cfg_file)])


def test_a_pretraining_config_is_sent_to_tools_train_py():
    proc = run_finetune("--cfg_file", "cfgs/waymo/bevmae_pretrain.yaml")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().startswith("cfgs/waymo/bevmae_pretrain.yaml: MODEL.NAME 'BEVMAE' is a pre-training "
                                          "config; pre-train with `python tools/train.py --cfg_file "
                                          "cfgs/waymo/bevmae_pretrain.yaml`")


def test_config_errors_name_the_file(tmp_path):
    missing = tmp_path / "nowhere.yaml"
    with pytest.raises(SystemExit, match=f"config error in {missing}: "):
        openpcdet_train.main(["--cfg_file", str(missing)])
    empty = tmp_path / "empty.yaml"
    empty.write_text("CLASS_NAMES: [Vehicle]\n")
    with pytest.raises(SystemExit, match=f"{empty}: no MODEL.NAME; give an OpenPCDet detector config"):
        openpcdet_train.main(["--cfg_file", str(empty)])
    with pytest.raises(SystemExit):  # argparse: --cfg_file is required
        openpcdet_train.main([])


# ------------------------------------------------------------------ --batch_size and --dist_timeout in the hand-off
# OpenPCDet's train.py / test.py divide their --batch_size by what init_dist_<launcher> returns: 1 (none), the
# world size (slurm), torch.cuda.device_count() of one node (pytorch). Ours is the total over all ranks of all nodes.

@pytest.mark.parametrize("total, launcher, world, gpus, passed, per_rank", [
    (32, "pytorch", 8, 8, 32, 4),     # 1 node x 8 GPUs: 32 // 8 = 4 per GPU, 8 ranks -> 32
    (64, "pytorch", 16, 8, 32, 4),    # 2 nodes x 8: OpenPCDet gets 32, 32 // 8 = 4 per GPU, 16 ranks -> 64
    (128, "pytorch", 32, 8, 32, 4),   # 4 nodes x 8
    (32, "pytorch", 4, 8, 64, 8),     # 4 ranks on an 8-GPU node: 64 // 8 = 8 per rank, 4 ranks -> 32
    (64, "slurm", 16, 8, 64, 4),      # slurm: OpenPCDet divides by the world size itself
    (6, "none", 1, 0, 6, 6),          # one process takes it all
])
def test_openpcdet_batch_size_keeps_the_total_over_all_ranks(total, launcher, world, gpus, passed, per_rank):
    assert openpcdet_train.openpcdet_batch_size(total, launcher, world, gpus) == (passed, per_rank)


@pytest.mark.parametrize("total, launcher, world, gpus, match", [
    (50, "pytorch", 16, 8, "--batch_size 50 is the total over all 16 ranks and must be divisible by it"),
    (50, "slurm", 16, 8, "use a multiple of 16"),
    (16, "pytorch", 2, 0, r"torch.cuda.device_count\(\), which is 0 here"),
    (16, "mpi", 2, 8, "use none, pytorch or slurm"),
])
def test_openpcdet_batch_size_refusals(total, launcher, world, gpus, match):
    with pytest.raises(openpcdet_train.HandOffError, match=match):
        openpcdet_train.openpcdet_batch_size(total, launcher, world, gpus)


def hand_off_argv(tmp_path, argv, env, gpus_per_node=8):
    tools = tmp_path / "OpenPCDet" / "tools"
    (tools / "cfgs" / "waymo_models").mkdir(parents=True, exist_ok=True)
    cfg_file = tools / "cfgs" / "waymo_models" / "centerpoint.yaml"
    cfg_file.write_text("MODEL: {NAME: CenterPoint}\n")
    cfg = EasyDict(MODEL=EasyDict(NAME="CenterPoint"))
    return openpcdet_train.openpcdet_argv(["--cfg_file", str(cfg_file)] + argv, cfg, cfg_file, tools.resolve(),
                                          env=env, gpus_per_node=gpus_per_node)


def test_the_hand_off_passes_a_batch_openpcdet_divides_into_the_same_frames_per_rank(tmp_path):
    # 2 nodes x 8 GPUs under torchrun, --batch_size 64 in all; --dist_timeout (ours only) dropped in both forms
    env = {"WORLD_SIZE": "16", "LOCAL_WORLD_SIZE": "8", "RANK": "9", "LOCAL_RANK": "1"}
    out, _, notes = hand_off_argv(tmp_path, ["--launcher", "pytorch", "--batch_size", "64", "--dist_timeout", "60",
                                             "--epochs", "3", "--set", "OPTIMIZATION.LR", "0.006"], env)
    assert out == ["--cfg_file", "cfgs/waymo_models/centerpoint.yaml", "--launcher", "pytorch", "--batch_size", "32",
                   "--epochs", "3", "--set", "OPTIMIZATION.LR", "0.006"]
    assert int(out[out.index("--batch_size") + 1]) // 8 * 16 == 64  # OpenPCDet: // device_count, x 16 ranks
    assert notes == [
        "--batch_size 64 is the total over 16 ranks (4 per rank); OpenPCDet's train.py and test.py divide their "
        "--batch_size by the 8 GPUs of one node under --launcher pytorch, so they are given --batch_size 32 (their "
        "log's total_batch_size counts one node: 32)",
        "--dist_timeout is not passed on: OpenPCDet's train.py has no such flag; its process group keeps torch's "
        "default timeout"]
    out, _, notes = hand_off_argv(tmp_path, ["--launcher=pytorch", "--batch_size=32", "--dist_timeout=60"],
                                  {"WORLD_SIZE": "8"})
    assert out[2:] == ["--launcher", "pytorch", "--batch_size", "32"] and len(notes) == 1  # one node: unchanged
    # slurm: OpenPCDet divides by the world size, the total passes unchanged; no launcher: unchanged
    out, _, notes = hand_off_argv(tmp_path, ["--launcher", "slurm", "--batch_size", "64"], {"SLURM_NTASKS": "16"})
    assert out[-2:] == ["--batch_size", "64"] and notes == []
    out, _, _ = hand_off_argv(tmp_path, ["--batch_size", "6"], {})
    assert out[-2:] == ["--batch_size", "6"]
    # without --batch_size each rank takes BATCH_SIZE_PER_GPU in both: nothing to translate, no launcher env read
    out, _, _ = hand_off_argv(tmp_path, ["--launcher", "pytorch"], {})
    assert out[2:] == ["--launcher", "pytorch"]
    with pytest.raises(openpcdet_train.HandOffError, match=r"WORLD_SIZE is 'not set'; start the run with torchrun"):
        hand_off_argv(tmp_path, ["--launcher", "pytorch", "--batch_size", "64"], {})
    with pytest.raises(openpcdet_train.HandOffError, match="must be divisible"):
        hand_off_argv(tmp_path, ["--launcher", "slurm", "--batch_size", "20"], {"SLURM_NTASKS": "16"})


def test_evaluation_passes_the_batch_the_same_way(tmp_path):
    from pcdet_bevmae.openpcdet.evaluate import openpcdet_test_argv

    tools = tmp_path / "tools"
    tools.mkdir()
    notes = []
    out = openpcdet_test_argv(["--launcher", "pytorch", "--batch_size", "128", "--eval_all"], tools,
                              env={"WORLD_SIZE": "16"}, gpus_per_node=8, notes=notes)
    assert out == ["--launcher", "pytorch", "--batch_size", "64", "--eval_all"] and len(notes) == 1
    assert openpcdet_test_argv(["--batch_size=4"], tools, env={}, gpus_per_node=0) == ["--batch_size", "4"]


def test_the_preemption_flags_stay_with_our_pre_training(tmp_path):
    out, _, notes = hand_off_argv(tmp_path, ["--ckpt_save_iters", "500", "--ckpt_save_minutes=30",
                                             "--stop_signals", "SIGTERM,SIGUSR1", "--epochs", "3"], {})
    assert out == ["--cfg_file", "cfgs/waymo_models/centerpoint.yaml", "--epochs", "3"]
    assert [n.split(" is not passed on")[0] for n in notes] == ["--ckpt_save_iters", "--ckpt_save_minutes",
                                                               "--stop_signals"]
