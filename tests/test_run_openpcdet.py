"""python -m pcdet_bevmae.openpcdet.run_scripts SCRIPT: one of OpenPCDet's scripts run as `python SCRIPT` would,
with its folder on sys.path and OpenPCDet's numpy-scalar checkpoints readable; without OpenPCDet, the fix."""
import json
import pickle
import sys

import numpy as np
import pytest
import torch

from conftest import run_python
from pcdet_bevmae.openpcdet import bridge as openpcdet
from pcdet_bevmae.openpcdet.run_scripts import run_script

FAKE_SCRIPT = '''
import json, sys, torch
import sibling  # OpenPCDet's tools import their neighbours (_init_path, test, train_utils)
state = torch.load(sys.argv[2], weights_only=True)
json.dump({"argv": sys.argv, "sibling": sibling.NAME, "lr": float(state["lr"])}, open(sys.argv[-1], "w"))
'''


def run_module(*argv):
    """`python -m pcdet_bevmae.openpcdet.run_scripts *argv`, in this process."""
    return run_python("pcdet_bevmae.openpcdet.run_scripts", argv)


def test_the_script_runs_as_python_would_run_it_and_reads_numpy_scalars(tmp_path):
    tools = tmp_path / "tools"
    tools.mkdir()
    (tools / "sibling.py").write_text("NAME = 'sibling of train.py'\n")
    script = tools / "train.py"
    script.write_text(FAKE_SCRIPT)
    ckpt = tmp_path / "ckpt.pth"
    torch.save({"lr": np.float64(0.003)}, ckpt)  # what OpenPCDet's optimizer_state holds
    with pytest.raises(pickle.UnpicklingError):  # torch's default weights-only load refuses it
        torch.load(ckpt, weights_only=True)
    saved_argv, saved_path = list(sys.argv), list(sys.path)
    out = tmp_path / "out.json"
    run_script(script, ["--ckpt", str(ckpt), "--set", "A.B", "1", str(out)])
    assert json.loads(out.read_text()) == {"argv": [str(script), "--ckpt", str(ckpt), "--set", "A.B", "1",
                                                    str(out)], "sibling": "sibling of train.py", "lr": 0.003}
    assert (sys.argv, sys.path) == (saved_argv, saved_path)  # put back
    sys.modules.pop("sibling", None)


def test_usage_and_a_missing_script():
    proc = run_module("--help")
    assert proc.returncode == 0 and proc.stdout.startswith("usage: python -m pcdet_bevmae.openpcdet.run_scripts")
    proc = run_module("nowhere/train.py", "--cfg_file", "x.yaml")
    assert proc.returncode == 1 and proc.stderr.strip().startswith("nowhere/train.py: no such file")


@pytest.mark.skipif(openpcdet.pcdet_importable(), reason="OpenPCDet is importable here")
def test_without_openpcdet_it_names_the_fix(tmp_path):
    script = tmp_path / "train.py"
    script.write_text("raise SystemExit('must not run')\n")
    proc = run_module(script, "--cfg_file", "x.yaml")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.strip() == (f"{script} needs OpenPCDet importable with the plugin registered: pcdet is not "
                                   "installed (OpenPCDet: github.com/open-mmlab/OpenPCDet); install OpenPCDet into "
                                   "this environment (docs/install.md)")
