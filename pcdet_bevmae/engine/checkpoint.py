"""Saving, finding and loading checkpoints, and the one way weights of a checkpoint are matched to a model.

A checkpoint holds only tensors and plain Python values, so `torch.load(path, weights_only=True)`
reads it without running any pickled code.

`plan_transfer` says, for every weight of a model, whether a state dict updates it (same name and shape, or a
spconv 1.x layout that converts) and why not otherwise; `apply_plan` loads a plan in memory. Every load goes
through them: `load_pretrained` (--pretrained_model), `load_model_state` (resume), the detector loader of
`transfer`, `check_transfer`, and the probe's encoder.
"""
import logging
import os
import re
import uuid
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from ..version import __version__

_LOG = logging.getLogger(__name__)
_EPOCH_FILE = re.compile(r"^checkpoint_epoch_(\d+)\.pth$")
SPCONV1_TO_NATIVE = "spconv 1.x [kD,kH,kW,in,out] -> [kD,kH,kW,out,in]"
SPCONV1_TO_KRSC = "spconv 1.x [kD,kH,kW,in,out] -> KRSC [out,kD,kH,kW,in]"


class CheckpointError(RuntimeError):
    def __init__(self, filename, message):
        super().__init__(f"checkpoint {filename}: {message}")
        self.filename = filename


def unwrap_model(model):
    if isinstance(model, (nn.parallel.DistributedDataParallel, nn.DataParallel)):
        return model.module
    return model


def _plain(obj, where):
    """A copy of `obj` made of CPU tensors and plain Python values only."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, dict):
        out = OrderedDict() if isinstance(obj, OrderedDict) else {}
        for key, value in obj.items():
            out[_plain(key, where)] = _plain(value, f"{where}[{key!r}]")
        # state_dict() keeps per-module versions there; load_state_dict reads them.
        if hasattr(obj, "_metadata"):
            out._metadata = _plain(obj._metadata, f"{where}._metadata")
        return out
    if isinstance(obj, (list, tuple)):
        items = (_plain(v, f"{where}[{i}]") for i, v in enumerate(obj))
        return list(items) if isinstance(obj, list) else tuple(items)
    raise TypeError(f"{where}: {type(obj).__name__} cannot be stored in a weights-only checkpoint")


def checkpoint_state(model, optimizer=None, epoch=None, it=None):
    return {
        "epoch": None if epoch is None else int(epoch),
        "it": None if it is None else int(it),
        "model_state": _plain(unwrap_model(model).state_dict(), "model_state"),
        "optimizer_state": None if optimizer is None else _plain(optimizer.state_dict(), "optimizer_state"),
        "version": "pcdet_bevmae+" + __version__,
    }


def save_checkpoint(state, filename):
    """Write atomically: a crash leaves either the old file or the new one under `filename`."""
    filename = os.fspath(filename)
    directory = os.path.dirname(os.path.abspath(filename))
    os.makedirs(directory, exist_ok=True)
    tmp = os.path.join(directory, f".{os.path.basename(filename)}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "xb") as f:
            torch.save(state, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, filename)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    try:  # make the rename itself durable
        dir_fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


def _epoch_files(ckpt_dir):
    try:
        names = os.listdir(ckpt_dir)
    except FileNotFoundError:
        return []
    found = []
    for name in names:
        match = _EPOCH_FILE.match(name)
        path = os.path.join(ckpt_dir, name)
        if match and os.path.isfile(path):
            found.append((int(match.group(1)), os.path.getmtime(path), path))
    return sorted(found, reverse=True)


def checkpoint_files(ckpt_dir):
    """Paths of the checkpoint_epoch_<N>.pth files, newest (highest N, then latest mtime) first."""
    return [path for _, _, path in _epoch_files(ckpt_dir)]


def prune_checkpoints(ckpt_dir, max_keep):
    """Delete the oldest epoch checkpoints so that max_keep - 1 remain, leaving room for one more."""
    if max_keep < 1:
        raise ValueError(f"max_keep must be at least 1, got {max_keep}")
    removed = checkpoint_files(ckpt_dir)[max_keep - 1:]
    for path in removed:
        try:
            os.remove(path)
        except FileNotFoundError:
            pass
    return removed


def _numpy_scalar_globals():
    try:
        import numpy._core.multiarray  # noqa: F401  (numpy >= 2; only a shim on 1.26)
        core = np._core
    except ImportError:
        core = np.core
    allowed = [core.multiarray.scalar, np.dtype]
    if core is not getattr(np, "core", core):  # also the pre-2.0 name, found in files numpy 1.x wrote
        allowed.append((core.multiarray.scalar, "numpy.core.multiarray.scalar"))
    dtypes = getattr(np, "dtypes", None)
    for name in ("Float64DType", "Float32DType", "Int64DType", "Int32DType", "BoolDType"):
        if dtypes is not None and hasattr(dtypes, name):
            allowed.append(getattr(dtypes, name))
    return allowed


_SAFE_DEPTH = [0]


@contextmanager
def numpy_scalars_allowed():
    """OpenPCDet's own checkpoints hold numpy scalars (the one-cycle lr in optimizer_state), which torch's
    weights-only unpickler refuses; let it rebuild numpy scalars and dtypes, nothing else beyond its defaults."""
    safe_globals = getattr(torch.serialization, "safe_globals", None)
    if safe_globals is None or _SAFE_DEPTH[0] > 0:  # torch's context removes its globals on exit: enter once
        _SAFE_DEPTH[0] += 1
        try:
            yield
        finally:
            _SAFE_DEPTH[0] -= 1
        return
    allowed = _numpy_scalar_globals()
    context = safe_globals(allowed)
    try:
        context.__enter__()
    except (TypeError, ValueError, AttributeError):  # a torch without the (obj, name) form
        context = safe_globals([g for g in allowed if not isinstance(g, tuple)])
        context.__enter__()
    _SAFE_DEPTH[0] += 1
    try:
        yield
    finally:
        _SAFE_DEPTH[0] -= 1
        context.__exit__(None, None, None)


def _read(filename, map_location):
    filename = os.fspath(filename)
    if not os.path.isfile(filename):
        raise FileNotFoundError(2, "checkpoint not found", filename)
    try:
        with numpy_scalars_allowed():
            return torch.load(filename, map_location=map_location, weights_only=True)
    except Exception as e:
        raise CheckpointError(filename, f"cannot be read ({type(e).__name__}: {e})") from e


def load_checkpoint(filename, map_location="cpu"):
    state = _read(filename, map_location)
    if not isinstance(state, dict) or "model_state" not in state:
        raise CheckpointError(os.fspath(filename), "has no 'model_state' entry")
    return state


def find_resume_checkpoint(ckpt_dir, logger=None):
    """(path, state) of the newest checkpoint_epoch_<N>.pth in `ckpt_dir` that loads (highest N, then latest
    mtime), else (None, None); unreadable files are skipped with a warning."""
    logger = logger or _LOG
    for path in checkpoint_files(ckpt_dir):
        try:
            return path, load_checkpoint(path)
        except (CheckpointError, OSError) as e:
            logger.warning("Skipping checkpoint that does not load: %s", e)
    return None, None


# ----------------------------------------------------------------------------------------------------------
# Matching a state dict to a model


def top_module(key):
    return key.split(".", 1)[0]


def shape_of(value):
    return tuple(value.shape) if hasattr(value, "shape") else None


def spconv_weight_keys(model):
    """State-dict keys of the weights of every spconv convolution in `model`."""
    try:
        from spconv.pytorch.conv import SparseConvolution
    except ImportError:  # pragma: no cover - spconv is a dependency
        return set()
    return {(f"{name}.weight" if name else "weight") for name, module in unwrap_model(model).named_modules()
            if isinstance(module, SparseConvolution)}


def convert_spconv1(value, expected_shape):
    """A spconv 1.x weight [kD,kH,kW,in,out] in the model's layout, as OpenPCDet's loader converts it.

    Returns (tensor, description), or None when neither conversion gives `expected_shape`.
    """
    if not isinstance(value, torch.Tensor) or value.dim() != 5:
        return None
    native = value.transpose(-1, -2)
    if tuple(native.shape) == tuple(expected_shape):
        return native.contiguous(), SPCONV1_TO_NATIVE
    krsc = value.permute(4, 0, 1, 2, 3)
    if tuple(krsc.shape) == tuple(expected_shape):
        return krsc.contiguous(), SPCONV1_TO_KRSC
    return None


@dataclass
class KeyPlan:
    key: str
    status: str  # load | convert | mismatch | missing
    expected: tuple
    found: tuple = None
    note: str = ""

    @property
    def updated(self):
        return self.status in ("load", "convert")


@dataclass
class TransferPlan:
    entries: list = field(default_factory=list)       # one KeyPlan per model key, in model order
    unexpected: list = field(default_factory=list)    # (key, shape) of checkpoint keys the model lacks
    converted: dict = field(default_factory=dict)     # key -> tensor in the model's layout

    def with_status(self, *statuses, prefixes=None):
        return [e for e in self.entries if e.status in statuses
                and (prefixes is None or top_module(e.key) in prefixes)]

    def not_updated(self, prefixes=None):
        return self.with_status("mismatch", "missing", prefixes=prefixes)

    def per_prefix(self, prefixes=None):
        """prefix -> (updated, total), for the given prefixes or all of the model's, in model order."""
        order = list(prefixes) if prefixes is not None else list(dict.fromkeys(top_module(e.key)
                                                                                for e in self.entries))
        counts = OrderedDict((p, [0, 0]) for p in order)
        for e in self.entries:
            p = top_module(e.key)
            if p in counts:
                counts[p][1] += 1
                counts[p][0] += e.updated
        return OrderedDict((p, tuple(v)) for p, v in counts.items())


def plan_transfer(target_state, source_state, spconv_keys=()):
    """What loading `source_state` into a model with `target_state` would do, key by key."""
    plan = TransferPlan(unexpected=[(k, shape_of(v)) for k, v in source_state.items() if k not in target_state])
    for key, value in target_state.items():
        expected = shape_of(value)
        if key not in source_state:
            plan.entries.append(KeyPlan(key, "missing", expected))
            continue
        found = shape_of(source_state[key])
        if found == expected:
            plan.entries.append(KeyPlan(key, "load", expected, found))
            continue
        converted = convert_spconv1(source_state[key], expected) if key in spconv_keys else None
        if converted is not None:
            plan.converted[key] = converted[0]
            plan.entries.append(KeyPlan(key, "convert", expected, found, converted[1]))
        else:
            plan.entries.append(KeyPlan(key, "mismatch", expected, found))
    return plan


def apply_plan(model, plan, source, everything=False, strict=False):
    """Load `plan` into `model` in memory: the tensors it updates, spconv 1.x ones converted. With `everything`,
    every key of `source` goes to torch's load_state_dict (`strict` then refuses a missing or unexpected key, and
    torch always refuses a misshapen one), as a resume wants. Returns torch's (missing_keys, unexpected_keys)."""
    model = unwrap_model(model)
    if not everything:
        values = {e.key: plan.converted.get(e.key, source.get(e.key)) for e in plan.entries if e.updated}
        return model.load_state_dict(values, strict=False)
    values = source
    if plan.converted:
        values = OrderedDict((k, plan.converted.get(k, v)) for k, v in source.items())
        if hasattr(source, "_metadata"):  # per-module versions, which load_state_dict reads
            values._metadata = source._metadata
    return model.load_state_dict(values, strict=strict)


def load_model_state(model, state_dict, strict=True, logger=None):
    """Load a full state dict for resuming; returns torch's (missing_keys, unexpected_keys)."""
    model = unwrap_model(model)
    plan = plan_transfer(model.state_dict(), state_dict, spconv_weight_keys(model))
    result = apply_plan(model, plan, state_dict, everything=True, strict=strict)
    logger = logger or _LOG
    for key in result.missing_keys:
        logger.warning("Missing from checkpoint: %s", key)
    for key in result.unexpected_keys:
        logger.warning("Not in model (ignored): %s", key)
    return result


@dataclass
class LoadReport:
    loaded: list = field(default_factory=list)
    missing: list = field(default_factory=list)
    mismatched: list = field(default_factory=list)  # (key, expected_shape, found_shape)
    unexpected: list = field(default_factory=list)
    per_prefix: dict = field(default_factory=dict)  # prefix -> (loaded, total)


def _log_plan(plan, report, prefixes, logger):
    for entry in plan.with_status("convert"):
        logger.info("Converted %s from %s to %s (%s)", entry.key, entry.found, entry.expected, entry.note)
    for prefix, counts in plan.per_prefix(prefixes).items():
        report.per_prefix[prefix] = counts
        (logger.info if counts[1] else logger.warning)("%s: %d/%d", prefix, *counts)
    for entry in plan.not_updated():
        logger.info("Not updated weight %s: expected shape %s, found %s",
                    entry.key, entry.expected, "absent" if entry.status == "missing" else entry.found)
    if report.unexpected:
        logger.info("Ignored %d checkpoint keys not in the model: %s",
                    len(report.unexpected), ", ".join(report.unexpected))


def load_planned(model, plan, source, filename, logger=None, strict=False, report_prefixes=None):
    """Report a plan and load it into `model`: the steps every load of pre-trained weights shares.

    Logs each spconv 1.x conversion, loaded/total per top-level module (all of the model's unless
    `report_prefixes` is given), each weight not updated and the checkpoint keys the model lacks; with
    strict=True raises ValueError, before changing the model, when a key under those prefixes would not be
    updated. `filename` only names the checkpoint in the messages.
    """
    logger = logger or _LOG
    report = LoadReport(loaded=[e.key for e in plan.entries if e.updated],
                        missing=[e.key for e in plan.with_status("missing")],
                        mismatched=[(e.key, e.expected, e.found) for e in plan.with_status("mismatch")],
                        unexpected=[k for k, _ in plan.unexpected])
    prefixes = report_prefixes if report_prefixes is not None else list(plan.per_prefix())
    _log_plan(plan, report, prefixes, logger)
    not_updated = plan.not_updated(prefixes)
    if strict and not_updated:
        lines = [f"  {e.key}: expected shape {e.expected}, found {'absent' if e.status == 'missing' else e.found}"
                 for e in not_updated]
        header = f"{len(not_updated)} weights not updated from {os.fspath(filename)}:"
        raise ValueError("\n".join([header] + lines))
    apply_plan(model, plan, source)
    logger.info("==> Done (loaded %d/%d)", len(report.loaded), len(plan.entries))
    return report


def load_pretrained(model, filename, logger=None, strict=False, report_prefixes=None):
    """Copy the tensors of `filename` whose name and shape match into `model` (spconv 1.x weights converted).

    Per top-level module prefix (all of the model's unless `report_prefixes` is given) logs
    loaded/total; with strict=True raises ValueError, before changing the model, when a key under
    those prefixes would not be updated.
    """
    model = unwrap_model(model)
    raw = _read(filename, "cpu")
    source = raw["model_state"] if isinstance(raw, dict) and "model_state" in raw else raw
    if not isinstance(source, dict):
        raise CheckpointError(os.fspath(filename), "holds neither 'model_state' nor a state dict")
    plan = plan_transfer(model.state_dict(), source, spconv_weight_keys(model))
    return load_planned(model, plan, source, filename, logger=logger, strict=strict,
                        report_prefixes=report_prefixes)
