"""tools/finetune.py without OpenPCDet: what it says for a detector config, a pre-training config and a broken
one (the hand-off itself, with OpenPCDet, is in test_openpcdet_bridge.py)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pcdet_bevmae.compat import openpcdet, openpcdet_train

REPO = Path(__file__).resolve().parents[1]
FINETUNE = REPO / "tools" / "finetune.py"
HAVE_PCDET = openpcdet.pcdet_importable()


def detector_cfg(tmp_path):
    path = tmp_path / "centerpoint.yaml"
    path.write_text("CLASS_NAMES: [Vehicle]\nMODEL:\n  NAME: CenterPoint\n")
    return path


def run_finetune(*argv):
    return subprocess.run([sys.executable, str(FINETUNE), *map(str, argv)], capture_output=True, text=True,
                          env=dict(os.environ, PYTHONWARNINGS="ignore"), timeout=120)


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
