"""Test hooks for tools/train.py runs, applied from outside the package when its modules are imported.

- `BEVMAE_TEST_NAN_LOSS="RANK:ITER[,RANK:ITER...]"`: the model's training loss is NaN on that rank at those
  (0-based) forward calls of the run, i.e. iterations of a run that did not resume.
- `BEVMAE_TEST_RECORD_MASKS=FILE`: every training batch's frame ids and BEV mask cells are appended to
  FILE.<rank> as one JSON line.
- `BEVMAE_TEST_KILL="RANK:ITER"`: that rank kills itself with SIGKILL in its forward call ITER (0-based, of this
  process), in the first attempt of a torchrun job only (TORCHELASTIC_RESTART_COUNT 0 or unset).

`env(...)` gives the environment a subprocess needs for them; `record_masks_here` records the masks of a run in
this process.
"""
import importlib.abc
import json
import os
import sys
from pathlib import Path

NAN_LOSS = "BEVMAE_TEST_NAN_LOSS"
RECORD_MASKS = "BEVMAE_TEST_RECORD_MASKS"
KILL = "BEVMAE_TEST_KILL"
HERE = Path(__file__).resolve().parent


def env(base=None, nan_loss=None, record_masks=None, kill=None):
    out = dict(os.environ if base is None else base)
    parts = [p for p in out.get("PYTHONPATH", "").split(os.pathsep) if p]
    out["PYTHONPATH"] = os.pathsep.join([str(HERE)] + [p for p in parts if p != str(HERE)])
    if nan_loss:
        out[NAN_LOSS] = nan_loss
    if record_masks:
        out[RECORD_MASKS] = str(record_masks)
    if kill:
        out[KILL] = kill
    return out


def record_masks_here(monkeypatch, record_masks):
    """BEVMAE_TEST_RECORD_MASKS for tools/train.py run in this process, until the test ends."""
    from pcdet_bevmae.engine import trainer

    monkeypatch.setenv(RECORD_MASKS, str(record_masks))
    monkeypatch.setattr(trainer, "load_data_to_device", _recording(trainer.load_data_to_device))


def _rank():
    import torch.distributed as dist
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _nan_iterations(rank, variable=NAN_LOSS):
    pairs = [item.split(":") for item in os.environ.get(variable, "").split(",") if item.strip()]
    return {int(it) for r, it in pairs if int(r) == rank}


def _killed_here(call):
    first_attempt = os.environ.get("TORCHELASTIC_RESTART_COUNT", "0") == "0"
    if first_attempt and call in _nan_iterations(_rank(), KILL):
        import signal
        os.kill(os.getpid(), signal.SIGKILL)


def _with_nan_loss(build_network):
    def build(*args, **kwargs):
        model = build_network(*args, **kwargs)
        forward, calls = model.forward, [0]

        def nan_forward(batch_dict):
            out = forward(batch_dict)
            if model.training:
                _killed_here(calls[0])
                if calls[0] in _nan_iterations(_rank()):
                    out[0]["loss"] = out[0]["loss"] * float("nan")
                calls[0] += 1
            return out
        model.forward = nan_forward
        return model
    return build


def _recording(load_data_to_device):
    def load(batch_dict, *args, **kwargs):
        cells = batch_dict.get("bev_mask_cells")
        line = {"frame_id": [str(f) for f in batch_dict.get("frame_id", [])],
                "cells": None if cells is None else cells.tolist()}
        with open(f"{os.environ[RECORD_MASKS]}.{_rank()}", "a") as f:
            f.write(json.dumps(line) + "\n")
        return load_data_to_device(batch_dict, *args, **kwargs)
    return load


def _patch(module):
    if module.__name__ == "pcdet_bevmae.models" and (os.environ.get(NAN_LOSS) or os.environ.get(KILL)):
        module.build_network = _with_nan_loss(module.build_network)
    if module.__name__ == "pcdet_bevmae.engine.trainer" and os.environ.get(RECORD_MASKS):
        module.load_data_to_device = _recording(module.load_data_to_device)


class _AfterImport(importlib.abc.MetaPathFinder):
    """Finds nothing itself: wraps the loader of the patched modules so `_patch` runs once they are executed."""
    names = ("pcdet_bevmae.models", "pcdet_bevmae.engine.trainer")

    def find_spec(self, name, path, target=None):
        if name not in self.names:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                exec_module = spec.loader.exec_module

                def run(module):
                    exec_module(module)
                    _patch(module)
                spec.loader.exec_module = run
                return spec
        return None


def install():
    if os.environ.get(NAN_LOSS) or os.environ.get(RECORD_MASKS) or os.environ.get(KILL):
        sys.meta_path.insert(0, _AfterImport())
