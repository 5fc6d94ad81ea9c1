"""tools/evaluate.py: OpenPCDet's test.py command line from ours, and the message without OpenPCDet."""
import sys
from pathlib import Path

import pytest

from conftest import run_python
from pcdet_bevmae.openpcdet import bridge as openpcdet
from pcdet_bevmae.openpcdet.evaluate import openpcdet_test_argv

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


def run_evaluate(*argv):
    """`python tools/evaluate.py *argv`, in this process."""
    return run_python(REPO / "tools" / "evaluate.py", argv)


@pytest.mark.skipif(openpcdet.pcdet_importable(), reason="OpenPCDet is importable here")
def test_without_openpcdet_it_says_how_to_install():
    proc = run_evaluate("--cfg_file", "x.yaml", "--ckpt", "y.pth")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    message = proc.stderr.strip()
    # the fix is pcdet importable in this very Python; OPENPCDET_ROOT alone cannot make test.py import it
    assert message.startswith("tools/evaluate.py runs OpenPCDet's tools/test.py, which imports pcdet, and `import "
                              f"pcdet` fails in {sys.executable}. Install OpenPCDet into this environment")
    assert "python setup.py develop" in message and "OPENPCDET_ROOT" not in message


@pytest.mark.skipif(openpcdet.pcdet_importable(), reason="OpenPCDet is importable here")
@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_help_works_without_openpcdet(flag):
    proc = run_evaluate(flag, "--cfg_file", "x.yaml")
    assert proc.returncode == 0 and proc.stderr == ""
    assert proc.stdout.startswith("usage: tools/evaluate.py --cfg_file DETECTOR_CFG --ckpt CKPT")
    assert "tools/evaluate.py --version" in proc.stdout and "--batch_size, the total over all GPUs of all nodes" in proc.stdout
    assert f"`import pcdet` fails in {sys.executable}" in proc.stdout  # why test.py's own flags are not listed
