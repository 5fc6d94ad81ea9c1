"""Where the OpenPCDet tests take `pcdet` from (tests/openpcdet_site): an importable OpenPCDet first, the source
tree in $OPENPCDET_SRC only when there is none; compiled ops stubbed only when they are missing; the same in
child interpreters through sitecustomize. Fake OpenPCDet trees, fresh interpreters: no OpenPCDet needed."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

SITE = Path(__file__).resolve().parent / "openpcdet_site"


def fake_openpcdet(root, mark):
    """root/pcdet with pcdet.ops.roi (a real `built_cuda` module, no `missing_cuda`) and root/tools."""
    ops = root / "pcdet" / "ops" / "roi"
    ops.mkdir(parents=True)
    (root / "pcdet" / "__init__.py").write_text(f"MARK = {mark!r}\n")
    (root / "pcdet" / "ops" / "__init__.py").write_text("")
    (ops / "__init__.py").write_text("")
    (ops / "built_cuda.py").write_text("BUILT = True\n")
    (ops / "utils.py").write_text("from . import built_cuda, missing_cuda\n")
    (root / "tools").mkdir()
    return root


def run(code, env=None, cwd=None):
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=cwd,
                          env={k: v for k, v in {**os.environ, **(env or {})}.items() if v is not None})
    return proc


PROLOGUE = f"import sys; sys.path.insert(0, {str(SITE)!r}); import openpcdet_env\n"


def test_installed_openpcdet_wins_over_the_source_tree(tmp_path):
    installed = fake_openpcdet(tmp_path / "installed", "installed")
    src = fake_openpcdet(tmp_path / "src", "snapshot")
    proc = run(PROLOGUE + f"sys.path.insert(1, {str(installed)!r})\n"
               f"origin = openpcdet_env.activate({str(src)!r})\n"
               "import pcdet, pcdet.ops.roi.utils as u\n"
               f"assert {str(src)!r} not in sys.path, sys.path\n"
               "print(origin, pcdet.MARK, u.built_cuda.BUILT, type(u.missing_cuda).__name__)\n",
               env={"PYTHONPATH": None})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["installed", f"({installed / 'pcdet'})", "installed", "True", "_StubModule"]


def test_source_tree_when_nothing_is_installed_and_calls_into_stubs_raise(tmp_path):
    src = fake_openpcdet(tmp_path / "src", "snapshot")
    proc = run(PROLOGUE + f"origin = openpcdet_env.activate({str(src)!r})\n"
               f"assert sys.path[-1] == {str(src)!r}\n"
               "import pcdet, pcdet.ops.roi.utils as u\n"
               "print(origin.split()[0], pcdet.MARK, u.built_cuda.BUILT)\n"
               "try:\n    u.missing_cuda.forward(1, 2)\n"
               "except openpcdet_env.StubbedCall as err:\n    print('raised', 'missing_cuda.forward' in str(err))\n"
               "import importlib.util\n"
               "print(importlib.util.find_spec('pcdet.datasets') is None)\n",  # stubs are for pcdet.ops.* only
               env={"PYTHONPATH": None})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["source", "snapshot", "True", "raised", "True", "True"]


def test_a_folder_without_openpcdet_is_refused(tmp_path):
    proc = run(PROLOGUE + f"openpcdet_env.activate({str(tmp_path)!r})\n", env={"PYTHONPATH": None})
    assert proc.returncode != 0
    assert f"OPENPCDET_SRC={tmp_path}: no OpenPCDet source tree there (pcdet/__init__.py missing)" in proc.stderr


def test_child_interpreters_get_the_same_pcdet_through_sitecustomize(tmp_path):
    src = fake_openpcdet(tmp_path / "src", "snapshot")
    proc = run("import pcdet, pcdet.ops.roi.utils as u; print(pcdet.MARK, type(u.missing_cuda).__name__)",
               env={"PYTHONPATH": str(SITE), "OPENPCDET_SRC": str(src)}, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["snapshot", "_StubModule"]
    # without $OPENPCDET_SRC the site folder does nothing
    proc = run("import importlib.util; print(importlib.util.find_spec('pcdet'))",
               env={"PYTHONPATH": str(SITE), "OPENPCDET_SRC": None}, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["None"]


@pytest.mark.parametrize("name", ["int", "float", "bool"])
def test_numpy_aliases_openpcdet_still_uses(tmp_path, name):
    src = fake_openpcdet(tmp_path / "src", "snapshot")
    proc = run(PROLOGUE + f"openpcdet_env.activate({str(src)!r})\n"
               f"import numpy as np; print(np.dtype(np.{name}) == np.dtype({name}))\n", env={"PYTHONPATH": None})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["True"]
