"""The version is written once (pcdet_bevmae/version.py); setup.py and every tools/*.py's --version show it."""
import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from pcdet_bevmae.version import version_requested

REPO = Path(__file__).resolve().parents[1]
TOOLS = sorted(p.name for p in (REPO / "tools").glob("*.py"))
# read from the file's text, not from the code under test
VERSION = re.search(r'^__version__ = "([^"]+)"$', (REPO / "pcdet_bevmae" / "version.py").read_text(), re.M).group(1)


def run(*cmd):
    return subprocess.run([sys.executable, *map(str, cmd)], capture_output=True, text=True, cwd=REPO, timeout=300,
                          env=dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1"))


@pytest.fixture(scope="module")
def versions():
    """{tool: completed process} of `python tools/<tool> --version`, the tools started side by side."""
    with ThreadPoolExecutor(4) as pool:
        return dict(zip(TOOLS, pool.map(lambda tool: run(REPO / "tools" / tool, "--version"), TOOLS)))


def test_every_tool_is_covered():
    assert {"train.py", "finetune.py", "evaluate.py", "create_infos.py", "probe.py", "split_scene.py"} <= set(TOOLS)


@pytest.mark.parametrize("tool", TOOLS)
def test_version_flag(tool, versions):
    proc = versions[tool]
    assert (proc.returncode, proc.stdout) == (0, f"pcdet_bevmae {VERSION}\n"), proc.stderr[-2000:]


def test_setup_py_reads_the_same_version():
    proc = run("setup.py", "--version")
    assert proc.returncode == 0 and proc.stdout.strip().splitlines()[-1] == VERSION


def test_split_scene_version_with_a_value_is_still_the_nuscenes_version():
    proc = run(REPO / "tools" / "split_scene.py", "--version", "v1.0-bogus")
    assert proc.returncode == 2 and "argument --version: invalid choice: 'v1.0-bogus'" in proc.stderr


@pytest.mark.parametrize("argv, asked", [(["--version"], True), (["--cfg_file", "x", "--version"], True),
                                         (["--cfg_file", "x"], False), (["--set", "A.B", "--version"], False)])
def test_version_requested(argv, asked):
    assert version_requested(argv) is asked
