"""The install's guards: one spconv wheel, the Makefile's torch / spconv choices (dry runs), setup.py's extras."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from pcdet_bevmae.backends.spconv_wheels import (SpconvWheelError, check_single_spconv, installed_spconv_wheels,
                                               spconv_extra_for_torch, wheel_for_torch)

REPO = Path(__file__).resolve().parents[1]


class Dist:
    def __init__(self, name):
        self.metadata = {"Name": name}


def test_spconv_wheel_names():
    dists = [Dist("spconv"), Dist("spconv_cu121"), Dist("Spconv-CU124"), Dist("spconv-plus"), Dist("cumm")]
    assert installed_spconv_wheels(dists) == ["spconv", "spconv-cu121", "spconv-cu124"]
    assert wheel_for_torch(None) == "spconv" and wheel_for_torch("12.4") == "spconv-cu124"
    assert wheel_for_torch("11.8") == "spconv-cu118"


@pytest.mark.parametrize("cuda, extra", [(None, "cpu"), ("11.8", "cu118"), ("12.1", "cu121"), ("12.4", "cu124"),
                                         ("12.6", "cu126"), ("12.4.1", "cu124")])
def test_the_spconv_wheel_for_each_torch_build_of_the_table(cuda, extra):
    assert spconv_extra_for_torch(cuda) == (extra, None)


def test_a_newer_cuda_12_takes_the_newest_wheel_with_a_note_and_others_are_refused():
    extra, note = spconv_extra_for_torch("12.8")
    assert extra == "cu126" and "newer than the newest spconv wheel's (12.6)" in note and "gpu.sh" in note
    assert wheel_for_torch("12.9") == "spconv-cu126"
    for cuda in ("13.0", "11.7", "10.2"):
        with pytest.raises(SpconvWheelError, match=f"torch is built for CUDA {cuda}, and no spconv wheel fits it"):
            spconv_extra_for_torch(cuda)
        assert wheel_for_torch(cuda) is None


@pytest.mark.parametrize("cuda, flag, out, code", [("'12.4'", "--extra", "cu124\n", 0),
                                                   ("'12.1'", "--wheel", "spconv-cu121\n", 0),
                                                   ("None", "--wheel", "spconv\n", 0), ("'13.0'", "--extra", "", 1)])
def test_the_makefiles_pick_reads_the_installed_torch(tmp_path, cuda, flag, out, code):
    """The file run as a script (what SPCONV_EXTRA=auto runs), with a stand-in torch whose version.cuda is given."""
    (tmp_path / "torch").mkdir()
    (tmp_path / "torch" / "__init__.py").write_text(f"class version:\n    cuda = {cuda}\n")
    proc = subprocess.run([sys.executable, str(REPO / "pcdet_bevmae" / "backends" / "spconv_wheels.py"), flag],
                          capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(tmp_path)))
    assert (proc.stdout, proc.returncode) == (out, code), proc.stderr
    if code:
        assert proc.stderr.startswith("SPCONV_EXTRA=auto: torch is built for CUDA 13.0")


def test_one_wheel_passes_two_are_refused_with_the_fix():
    assert check_single_spconv([Dist("spconv-cu121")], cuda_version="12.1") == ["spconv-cu121"]
    with pytest.raises(SpconvWheelError) as err:
        check_single_spconv([Dist("spconv"), Dist("spconv-cu124")], cuda_version="12.4")
    text = str(err.value)
    assert "2 spconv wheels are installed (spconv, spconv-cu124)" in text
    assert "pip uninstall -y spconv spconv-cu124 && pip install spconv-cu124" in text
    with pytest.raises(SpconvWheelError, match="pip install spconv "):  # a CPU torch keeps the CPU wheel
        check_single_spconv([Dist("spconv"), Dist("spconv-cu124")], cuda_version=None)


def test_import_refuses_a_second_spconv_wheel(tmp_path):
    """A second wheel's metadata next to the real one: `import pcdet_bevmae` stops with the message."""
    info = tmp_path / "spconv_cu121-2.3.8.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: spconv-cu121\nVersion: 2.3.8\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(REPO), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", "import pcdet_bevmae"], capture_output=True, text=True, env=env)
    assert proc.returncode != 0
    assert "SpconvWheelError: 2 spconv wheels are installed (spconv, spconv-cu121)" in proc.stderr
    assert "pip uninstall -y spconv spconv-cu121 && pip install spconv " in proc.stderr


def test_setup_offers_one_extra_per_spconv_build():
    text = (REPO / "setup.py").read_text()
    for extra in ("cpu", "cu118", "cu121", "cu124", "cu126"):
        wheel = "spconv" if extra == "cpu" else f"spconv-{extra}"
        assert re.search(rf'"{extra}": \["{wheel}>=2\.3"\]', text), extra


# ------------------------------------------------------------------------------------------ the Makefile, dry runs

def make_dry(venv, *args):
    proc = subprocess.run(["make", "-n", "-C", str(REPO), f"VENV={venv}", *args], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


@pytest.fixture
def venv(tmp_path):
    """A virtualenv as `make install` left it for SPCONV_EXTRA=cpu, TORCH=auto: stamps newer than setup.py."""
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").write_text("#!/bin/sh\nexit 0\n")
    (venv / "bin" / "python").chmod(0o755)
    future = (REPO / "setup.py").stat().st_mtime + 1000
    for name, age in ((".choice-spconv-cpu-torch-auto", 0), (".installed", 10), (".installed-test", 20)):
        (venv / name).touch()
        os.utime(venv / name, (future + age, future + age))
    return venv


def test_the_install_stamp_follows_the_chosen_spconv_wheel(venv):
    assert "pip install" not in make_dry(venv, "install", "SPCONV_EXTRA=cpu", "TORCH=auto")
    plan = make_dry(venv, "install", "SPCONV_EXTRA=cu121", "TORCH=auto")
    assert 'pip install -q -e ".[cu121,test]"' in plan
    assert 'grep -vx "spconv-cu121"' in plan  # any other spconv wheel is removed first
    plan = make_dry(venv, "install", "SPCONV_EXTRA=cu118", "TORCH=keep")
    assert 'pip install -q -e ".[cu118,test]"' in plan and '"keep"' in plan


def test_test_core_ignores_openpcdet_src(venv):
    plan = make_dry(venv, "test-core", "SPCONV_EXTRA=cpu", "TORCH=auto", "OPENPCDET_SRC=/somewhere/OpenPCDet")
    line = next(line for line in plan.splitlines() if "pytest" in line)
    assert line.startswith("env -u OPENPCDET_SRC ")


STUB_PYTHON = """#!/bin/sh
echo "$*" >> "$STUB_LOG"
case "$*" in
    "-c import torch") [ -n "$HAVE_TORCH" ] && exit 0; exit 1 ;;
    -c*) echo "torch 2.13.0, CUDA None"; exit 0 ;;
    *--extra-index-url*) exit 0 ;;
    *"-m pip install"*) [ -n "$LOCAL_WHEEL" ] && exit 0; exit 1 ;;
esac
"""


@pytest.mark.parametrize("mode,have_torch,local_wheel,code,pip_calls", [
    ("auto", True, False, 0, []),                                      # a torch there is kept
    ("auto", False, True, 0, ["torch==2.13.0+cpu"]),                   # CPU build from pip's own sources
    ("cpu", False, False, 0, ["torch==2.13.0+cpu", "torch==2.13.0+cpu --extra-index-url "
                                                   "https://download.pytorch.org/whl/cpu"]),
    ("keep", False, False, 1, []),
    ("cuda", False, False, 1, ["torch==2.13.0"]),
])
def test_install_torch_script(tmp_path, mode, have_torch, local_wheel, code, pip_calls):
    stub = tmp_path / "python"
    stub.write_text(STUB_PYTHON)
    stub.chmod(0o755)
    log = tmp_path / "log"
    env = dict(os.environ, STUB_LOG=str(log), HAVE_TORCH="1" if have_torch else "", LOCAL_WHEEL="1" if local_wheel else "")
    proc = subprocess.run(["sh", str(REPO / "tools" / "scripts" / "install_torch.sh"), str(stub), mode, "cpu", "2.13.0",
                           "https://download.pytorch.org/whl/cpu"], capture_output=True, text=True, env=env)
    assert proc.returncode == code, proc.stderr
    calls = [line.split("-m pip install -q ", 1)[1] for line in log.read_text().splitlines() if "pip install" in line]
    assert calls == pip_calls
    if mode == "keep":
        assert "VENV_ARGS=--system-site-packages TORCH=keep" in proc.stderr


def test_make_demo_with_another_extra_replaces_the_spconv_wheel(venv):
    """`make demo SPCONV_EXTRA=cu121` after a CPU install: the install is redone (the CPU wheel removed first)
    before the viz extra is added with the same wheel, never a second one next to the first."""
    future = (REPO / "setup.py").stat().st_mtime + 1030
    (venv / ".installed-viz").touch()
    os.utime(venv / ".installed-viz", (future, future))
    assert "pip " not in make_dry(venv, "demo", "SPCONV_EXTRA=cpu", "TORCH=auto")  # the same choice: nothing installed
    plan = make_dry(venv, "demo", "SPCONV_EXTRA=cu121", "TORCH=auto")
    lines = plan.splitlines()
    core = next(i for i, line in enumerate(lines) if '-e ".[cu121,test]"' in line)
    viz = next(i for i, line in enumerate(lines) if '-e ".[cu121,viz]"' in line)
    removal = next(i for i, line in enumerate(lines) if 'grep -vx "spconv-cu121"' in line)
    assert removal < core < viz and '.[cpu,' not in plan
