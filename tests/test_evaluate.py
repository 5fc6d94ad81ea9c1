"""tools/evaluate.py: OpenPCDet's test.py command line from ours, and the message without OpenPCDet."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pcdet_bevmae.compat import openpcdet
from pcdet_bevmae.compat.evaluate import openpcdet_test_argv

REPO = Path(__file__).resolve().parents[1]


def test_paths_become_those_test_py_reads_from_its_tools_folder(tmp_path, monkeypatch):
    tools = tmp_path / "OpenPCDet" / "tools"
    (tools / "cfgs" / "waymo_models").mkdir(parents=True)
    (tools / "cfgs" / "waymo_models" / "centerpoint.yaml").write_text("MODEL: {NAME: CenterPoint}\n")
    (tmp_path / "work").mkdir()
    monkeypatch.chdir(tmp_path / "work")
    argv = ["--cfg_file", "../OpenPCDet/tools/cfgs/waymo_models/centerpoint.yaml", "--batch_size", "4",
            "--ckpt=ckpt/e30.pth", "--ckpt_dir", "runs", "--local-rank", "0", "--eval_all",
            "--set", "DATA_CONFIG.DATA_PATH", "rel/path"]
    assert openpcdet_test_argv(argv, tools.resolve()) == [
        "--cfg_file", "cfgs/waymo_models/centerpoint.yaml", "--batch_size", "4",
        "--ckpt", str(tmp_path / "work" / "ckpt" / "e30.pth"), "--ckpt_dir", str(tmp_path / "work" / "runs"),
        "--local_rank", "0", "--eval_all", "--set", "DATA_CONFIG.DATA_PATH", "rel/path"]
    # a config outside OpenPCDet's tools/ stays absolute
    mine = tmp_path / "mine.yaml"
    mine.write_text("MODEL: {NAME: CenterPoint}\n")
    assert openpcdet_test_argv(["--cfg_file", str(mine)], tools.resolve()) == ["--cfg_file", str(mine)]


@pytest.mark.skipif(openpcdet.pcdet_importable(), reason="OpenPCDet is importable here")
def test_without_openpcdet_it_says_how_to_install():
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "evaluate.py"), "--cfg_file", "x.yaml", "--ckpt",
                           "y.pth"], capture_output=True, text=True, env=dict(os.environ, PYTHONWARNINGS="ignore"))
    assert proc.returncode == 1
    assert "OpenPCDet's tools/test.py" in proc.stderr and "setup.py develop" in proc.stderr
