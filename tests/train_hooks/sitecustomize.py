"""Run at start-up by the tools/train.py processes a test starts with this folder on PYTHONPATH: installs the
test hooks of hooks.py (chosen by environment variables there), then the interpreter's own sitecustomize, if
there is one further along sys.path (e.g. the OpenPCDet tests' one)."""
import importlib.machinery
import importlib.util
import os
import sys

_here = os.path.dirname(os.path.abspath(__file__))
if _here not in sys.path:
    sys.path.insert(0, _here)

import hooks  # noqa: E402

hooks.install()

# only further along: a folder before this one may hold the sitecustomize that ran this one
_rest = sys.path[[os.path.abspath(p or ".") for p in sys.path].index(_here) + 1:]
_spec = importlib.machinery.PathFinder.find_spec("sitecustomize", _rest)
if _spec is not None and _spec.loader is not None:
    _module = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_module)
