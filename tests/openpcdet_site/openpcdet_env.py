"""Making OpenPCDet importable for the tests that run inside it (`make test-openpcdet`).

`pcdet` is taken from wherever it already imports (an OpenPCDet installed the usual way, with its compiled
ops). Only when it does not is the source tree named by $OPENPCDET_SRC appended to sys.path (after
site-packages, so an installed OpenPCDet always wins). OpenPCDet's compiled extensions (`pcdet.ops.*`) and a few
optional third-party modules that only other datasets and image models import are then replaced by inert stub
modules: importing them works, calling anything in them raises. The stub finder sits at the end of
sys.meta_path, so every module that really exists is imported as usual.

Spawn-started DataLoader workers are fresh interpreters: the `sitecustomize.py` next to this file does the same
there, through PYTHONPATH (see `export_to_subprocesses`).
"""
import importlib.abc
import importlib.machinery
import importlib.util
import os
import sys
import types
from pathlib import Path

ENV_SRC = "OPENPCDET_SRC"
HERE = Path(__file__).resolve().parent

# Top-level modules stubbed when they are not installed. Nothing on the BEV-MAE path calls them:
# SharedArray (shared-memory caching, off by default), torchvision (image normalisation steps, image backbones).
OPTIONAL_MODULES = ("SharedArray", "torchvision")
# OpenPCDet modules replaced by a stub when a module they need at import is missing: the Argoverse 2 dataset
# (av2, pandas, and kornia functions it compiles with TorchScript, which current kornia no longer allows).
STUBBED_WITHOUT = {"pcdet.datasets.argo2.argo2_dataset": ("av2", "pandas", "kornia")}

_STUBBED = []


class StubbedCall(RuntimeError):
    pass


class _Inert:
    """Stands for any attribute of a stub module; calling it raises."""

    def __init__(self, qualname):
        self._qualname = qualname

    def __call__(self, *args, **kwargs):
        raise StubbedCall(f"{self._qualname} was called, but it is an inert test stub (the compiled op or "
                          "optional module is not available here)")

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _Inert(f"{self._qualname}.{name}")

    def __repr__(self):
        return f"<inert stub {self._qualname}>"


class _StubModule(types.ModuleType):
    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return _Inert(f"{self.__name__}.{name}")


class _StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Last on sys.meta_path, it answers only for the names no other finder found (`names` None); first on it,
    for exactly `names`."""

    def __init__(self, names=None):
        self.names = names

    def _wanted(self, fullname):
        if self.names is not None:
            return fullname in self.names
        return fullname.startswith("pcdet.ops.") or fullname.split(".")[0] in OPTIONAL_MODULES

    def find_spec(self, fullname, path=None, target=None):
        if self._wanted(fullname):
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        module = _StubModule(spec.name)
        module.__path__ = []
        return module

    def exec_module(self, module):
        _STUBBED.append(module.__name__)


def _install_stub_finders():
    if any(isinstance(f, _StubFinder) for f in sys.meta_path):
        return
    replaced = {name for name, needs in STUBBED_WITHOUT.items()
                if any(importlib.util.find_spec(need) is None for need in needs)}
    if replaced:
        sys.meta_path.insert(0, _StubFinder(replaced))
    sys.meta_path.append(_StubFinder())


def source_tree(src):
    """The OpenPCDet checkout at `src` (a folder holding pcdet/ and tools/), or a ValueError saying what is wrong."""
    root = Path(src).expanduser().resolve()
    if not (root / "pcdet" / "__init__.py").is_file():
        raise ValueError(f"{ENV_SRC}={src}: no OpenPCDet source tree there (pcdet/__init__.py missing)")
    return root


def activate(src=None):
    """Make `import pcdet` work. Returns a one-line description of where pcdet comes from."""
    if importlib.util.find_spec("pcdet") is None:
        if not src:
            raise ValueError(f"pcdet is not importable and {ENV_SRC} is not set")
        root = str(source_tree(src))
        if root not in sys.path:
            sys.path.append(root)
        origin = f"source tree {root}"
    else:
        origin = f"installed ({Path(importlib.util.find_spec('pcdet').origin).parent})"
    _install_stub_finders()
    _numpy_aliases()
    return origin


def _numpy_aliases():
    """OpenPCDet master still writes np.int / np.float / np.bool (e.g. BaseBEVBackbone with a fractional
    upsample stride, as in nuscenes_models/transfusion_lidar.yaml), aliases numpy 1.24 removed: give them
    back as the builtins they stood for."""
    import numpy as np

    for name, builtin in (("int", int), ("float", float), ("bool", bool)):
        if name not in np.__dict__:
            setattr(np, name, builtin)


def activate_from_env():
    """For sitecustomize: activate when $OPENPCDET_SRC is set, never raise (a worker must still start)."""
    src = os.environ.get(ENV_SRC)
    if not src:
        return None
    try:
        return activate(src)
    except ValueError:
        return None


def export_to_subprocesses(src):
    """Child interpreters (spawn workers, subprocesses) activate too: this folder on PYTHONPATH, the source in
    $OPENPCDET_SRC."""
    os.environ[ENV_SRC] = str(src)
    parts = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if str(HERE) not in parts:
        os.environ["PYTHONPATH"] = os.pathsep.join([str(HERE)] + parts)


def stubbed_modules():
    return list(_STUBBED)


def cuda_calls_fall_back_to_cpu():
    """Without CUDA, `Tensor.cuda()` / `Module.cuda()` return the object unchanged: OpenPCDet calls them
    unconditionally (CenterHead's constructor, tools/train.py, load_data_to_gpu). Returns whether it patched."""
    import torch

    if torch.cuda.is_available() or getattr(torch.Tensor.cuda, "_bevmae_cpu_fallback", False):
        return False

    def tensor_cuda(self, *args, **kwargs):
        return self

    def module_cuda(self, device=None):
        return self

    tensor_cuda._bevmae_cpu_fallback = module_cuda._bevmae_cpu_fallback = True
    torch.Tensor.cuda = tensor_cuda
    torch.nn.Module.cuda = module_cuda
    return True
