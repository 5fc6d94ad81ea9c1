"""Let spconv 2.x train on a machine without a GPU.

spconv's backward ops ask torch for the current CUDA stream, which raises when no driver is present.
The CPU kernels ignore the stream handle, so on a CPU-only machine we hand them 0 instead.
"""
import importlib

import torch

_PATCHED_MODULES = ("spconv.pytorch.ops", "spconv.pytorch.utils", "spconv.pytorch.hash")
_applied = False


def _cpu_stream():
    return 0


def apply():
    """Idempotent; does nothing when CUDA is available."""
    global _applied
    if _applied or torch.cuda.is_available():
        return
    for name in _PATCHED_MODULES:
        try:
            module = importlib.import_module(name)
        except ImportError:
            continue
        if hasattr(module, "get_current_stream"):
            module.get_current_stream = _cpu_stream
    _applied = True
