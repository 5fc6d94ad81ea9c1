"""Importing the package changes nothing outside it: spconv's functions, torch's thread and module plumbing and
(with OpenPCDet) its template classes are the same objects before and after `import pcdet_bevmae` and its
sub-packages. The spconv CPU patches apply on the first CPU forward of the package's encoders instead.

Each check runs in a fresh interpreter, so what earlier tests imported or patched does not count."""
import json
import subprocess
import sys
import textwrap

SNAPSHOT = textwrap.dedent('''
    import importlib
    import inspect
    import json
    import sys

    import torch

    PACKAGE_MODULES = ("pcdet_bevmae", "pcdet_bevmae.models", "pcdet_bevmae.engine.trainer",
                       "pcdet_bevmae.datasets", "pcdet_bevmae.transfer", "pcdet_bevmae.probe")
    # Registration into OpenPCDet replaces these on purpose (openpcdet/bridge.py): not side effects.
    REGISTERED = {"pcdet.datasets.dataset.DatasetTemplate." + name
                  for name in ("__init__", "prepare_data", "collate_batch")}


    def module_or_none(name):
        try:
            return importlib.import_module(name)
        except Exception:
            return None


    def callables_of(prefix, namespace, found):
        for name, value in namespace.items():
            if callable(value) or isinstance(value, (staticmethod, classmethod)):
                found[f"{prefix}.{name}"] = value


    def spconv_objects(found):
        for name in ("spconv.pytorch.ops", "spconv.pytorch.utils", "spconv.pytorch.hash"):
            module = module_or_none(name)
            if module is not None:
                callables_of(name, vars(module), found)
        from spconv.pytorch import conv, functional, ops

        found["spconv.pytorch.ops.SpconvOps"] = ops.SpconvOps
        found["spconv.pytorch.ops.SpconvOps.scatter_add_cpu"] = ops.SpconvOps.scatter_add_cpu
        callables_of("spconv.pytorch.conv.SparseConvolution", vars(conv.SparseConvolution), found)
        found["spconv.pytorch.conv.SparseConvolution._conv_forward"] = inspect.getattr_static(
            conv.SparseConvolution, "_conv_forward")
        for name, value in vars(functional).items():
            if isinstance(value, type) and issubclass(value, torch.autograd.Function):
                for method in ("forward", "backward"):
                    found[f"spconv.pytorch.functional.{name}.{method}"] = inspect.getattr_static(value, method)


    def torch_objects(found):
        for name in ("set_num_threads", "get_num_threads", "set_num_interop_threads", "load", "save",
                     "autocast", "is_autocast_enabled", "get_autocast_dtype"):
            found[f"torch.{name}"] = getattr(torch, name)
        for name in ("__call__", "cuda", "load_state_dict", "state_dict", "train"):
            found[f"torch.nn.Module.{name}"] = getattr(torch.nn.Module, name)
        found["torch.Tensor.cuda"] = torch.Tensor.cuda
        found["torch.serialization.load"] = torch.serialization.load
        found["torch.autograd.Function.apply"] = inspect.getattr_static(torch.autograd.Function, "apply")


    # Imported once, before the first snapshot: a pcdet that does not import here is left out of both.
    PCDET_CLASSES = {f"{module}.{cls}": getattr(module_or_none(module), cls, None) for module, cls in (
        ("pcdet.datasets.dataset", "DatasetTemplate"),
        ("pcdet.models.detectors.detector3d_template", "Detector3DTemplate"))}


    if sys.argv[1] == "with-pcdet":  # tests/test_openpcdet_bridge.py: pcdet must be there to compare
        assert None not in PCDET_CLASSES.values(), f"pcdet does not import here: {PCDET_CLASSES}"


    def pcdet_objects(found):
        for prefix, cls in PCDET_CLASSES.items():
            if cls is not None:
                callables_of(prefix, vars(cls), found)
        if sys.argv[1] != "with-pcdet":  # there the registration's replacements are what the test expects to see
            for name in REGISTERED:
                found.pop(name, None)


    def snapshot():
        found = {}
        spconv_objects(found)
        torch_objects(found)
        pcdet_objects(found)
        found["threads"] = torch.get_num_threads()
        found["safe_globals"] = tuple(map(id, getattr(torch.serialization, "get_safe_globals", list)()))
        return found


    def describe(value):
        if isinstance(value, (int, tuple)) or value is None:
            return repr(value)
        return f"{getattr(value, '__qualname__', type(value).__qualname__)} at {id(value):#x}"


    def changed(before, after):
        """'name: before -> after' for each name whose object is not the same one (plain values: not equal)."""
        differs = []
        for name in sorted(set(before) | set(after)):
            old, new = before.get(name), after.get(name)
            if not (old == new if isinstance(old, (int, tuple)) else old is new):
                differs.append(f"{name}: {describe(old)} -> {describe(new)}")
        return differs


    before = snapshot()
    for name in PACKAGE_MODULES:
        importlib.import_module(name)
    if sys.argv[1] == "apply":
        from pcdet_bevmae.backends import spconv_cpu

        spconv_cpu.apply()
    print(json.dumps(changed(before, snapshot())))
''')

FIRST_FORWARD = textwrap.dedent('''
    import numpy as np
    import torch
    from easydict import EasyDict

    from spconv.pytorch import conv

    from pcdet_bevmae.models import VoxelResBackBone8x


    def patched():
        """Whether spconv's conv forward is the patch's wrapper (functools.wraps leaves __wrapped__)."""
        return hasattr(conv.SparseConvolution._conv_forward, "__wrapped__")


    assert not patched(), "applied before any forward"
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    sites = np.unique(np.c_[rng.integers(0, 41, 200), rng.integers(0, 32, 200), rng.integers(0, 32, 200)], axis=0)
    coords = torch.from_numpy(np.c_[np.zeros(len(sites)), sites].astype(np.int32))
    encoder = VoxelResBackBone8x(EasyDict(), 5, np.array([32, 32, 40]))
    out = encoder({"voxel_features": torch.randn(len(sites), 5), "voxel_coords": coords, "batch_size": 1})
    out["encoded_spconv_tensor"].features.sum().backward()  # without CUDA, only with the stream patch
    print(patched())
''')


def run(script, *args):
    proc = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout.strip().splitlines()[-1]


def test_import_changes_nothing_outside_the_package():
    assert json.loads(run(SNAPSHOT, "import")) == []


def test_the_comparison_sees_the_spconv_patches():
    changed = json.loads(run(SNAPSHOT, "apply"))
    names = {line.split(":")[0] for line in changed}
    assert "spconv.pytorch.ops.SpconvOps" in names
    assert "spconv.pytorch.ops.SpconvOps.scatter_add_cpu" in names
    assert "spconv.pytorch.conv.SparseConvolution._conv_forward" in names
    assert "spconv.pytorch.functional.SparseConvFunction.forward" in names


def test_first_cpu_forward_of_the_encoder_applies_the_patches():
    assert run(FIRST_FORWARD) == "True"


LEAVES = textwrap.dedent('''
    import sys

    sys.modules["pcdet"] = None  # as when OpenPCDet is not installed, whatever this environment has
    import pcdet_bevmae.config
    import pcdet_bevmae.defaults
    import pcdet_bevmae.geometry
    import pcdet_bevmae.probe.report  # tools/probe.py --report
    import pcdet_bevmae.schema

    print(sorted(name for name in ("torch", "spconv", "pcdet") if sys.modules.get(name) is not None))
''')


def test_the_settings_geometry_and_report_modules_import_without_torch():
    assert run(LEAVES) == "[]"
