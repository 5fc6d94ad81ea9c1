"""Run at start-up by interpreters that the OpenPCDet tests start (spawn-started DataLoader workers,
subprocesses), through PYTHONPATH: the same `pcdet` set-up as the test process, then the interpreter's own
sitecustomize, if there is one further along sys.path."""
import importlib.machinery
import importlib.util
import os
import sys

_here = os.path.dirname(os.path.abspath(__file__))
if _here not in sys.path:
    sys.path.insert(0, _here)

import openpcdet_env  # noqa: E402

openpcdet_env.activate_from_env()

# only further along: a folder before this one may hold the sitecustomize that ran this one
_rest = sys.path[[os.path.abspath(p or ".") for p in sys.path].index(_here) + 1:]
_spec = importlib.machinery.PathFinder.find_spec("sitecustomize", _rest)
if _spec is not None and _spec.loader is not None:
    _module = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(_module)
