"""The version is written once (pcdet_bevmae/version.py); setup.py and every tools/*.py's --version show it."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import run_python
from pcdet_bevmae.version import version_requested

REPO = Path(__file__).resolve().parents[1]
TOOLS = sorted(p.name for p in (REPO / "tools").glob("*.py"))
# read from the file's text, not from the code under test
VERSION = re.search(r'^__version__ = "([^"]+)"$', (REPO / "pcdet_bevmae" / "version.py").read_text(), re.M).group(1)


def run(*cmd):
    """`python *cmd` in a process of its own, from the project root."""
    return subprocess.run([sys.executable, *map(str, cmd)], capture_output=True, text=True, cwd=REPO, timeout=300,
                          env=dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1"))


def run_tool(tool, *argv):
    """`python tools/<tool> *argv` from the project root, in this process."""
    return run_python(REPO / "tools" / tool, argv, cwd=REPO)


def test_every_tool_is_covered():
    assert {"train.py", "finetune.py", "evaluate.py", "create_infos.py", "probe.py", "split_scene.py"} <= set(TOOLS)


@pytest.mark.parametrize("tool", TOOLS)
def test_version_flag(tool):
    proc = run_tool(tool, "--version")
    assert (proc.returncode, proc.stdout) == (0, f"pcdet_bevmae {VERSION}\n"), proc.stderr[-2000:]


def test_setup_py_reads_the_same_version():
    proc = run("setup.py", "--version")
    assert proc.returncode == 0 and proc.stdout.strip().splitlines()[-1] == VERSION


def test_split_scene_version_with_a_value_is_still_the_nuscenes_version():
    proc = run_tool("split_scene.py", "--version", "v1.0-bogus")
    assert proc.returncode == 2 and "argument --version: invalid choice: 'v1.0-bogus'" in proc.stderr


@pytest.mark.parametrize("argv, asked", [(["--version"], True), (["--cfg_file", "x", "--version"], True),
                                         (["--cfg_file", "x"], False), (["--set", "A.B", "--version"], False)])
def test_version_requested(argv, asked):
    assert version_requested(argv) is asked
