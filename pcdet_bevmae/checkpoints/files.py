"""Saving, finding and loading checkpoints.

A checkpoint holds only tensors and plain Python values, so `torch.load(path, weights_only=True)`
reads it without running any pickled code. A resume loads through `weights.plan_transfer` / `weights.apply_plan`,
the one matching of names, shapes and spconv 1.x layouts; pre-trained weights load through
`transfer.load_pretrained`, which reads them with `read_weights`.
"""
import logging
import os
import re
import uuid
from contextlib import contextmanager

import numpy as np
import torch

from ..config import to_plain
from ..version import __version__
from .provenance import provenance
from .weights import apply_plan, plan_transfer, spconv_weight_keys, unwrap_model

_LOG = logging.getLogger(__name__)
_EPOCH_FILE = re.compile(r"^checkpoint_epoch_(\d+)\.pth$")
_ITER_FILE = re.compile(r"^checkpoint_iter_(\d+)\.pth$")   # inside an epoch, after iteration <N> of the run


class CheckpointError(RuntimeError):
    def __init__(self, filename, message):
        super().__init__(f"checkpoint {filename}: {message}")
        self.filename = filename


def _state_leaf(obj, where):
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"{where}: {type(obj).__name__} cannot be stored in a weights-only checkpoint")


def _plain(obj, where):
    """A copy of `obj` (a state_dict, with its per-module `_metadata` that load_state_dict reads) made of CPU
    tensors and plain Python values only."""
    return to_plain(obj, _state_leaf, keep_tuples=True, where=where)


def checkpoint_dict(model_state, provenance_entries, version=None, **training):
    """The one checkpoint layout: OpenPCDet's model_state and version, the `training` keys (epoch, it,
    optimizer_state; an exported encoder has none), and the `provenance.PROVENANCE_KEYS` entries."""
    return {**training, "model_state": model_state, "version": version or "pcdet_bevmae+" + __version__,
            **provenance_entries}


def checkpoint_state(model, optimizer=None, epoch=None, it=None, cfg=None, scaler=None):
    """OpenPCDet's checkpoint layout (epoch, it, model_state, optimizer_state, version) plus what made it
    (`provenance.PROVENANCE_KEYS`: the resolved `cfg` as a plain dict, its used_feature_list, the encoder class,
    the package version), and `scaler_state`, the GradScaler's state, when the run has one (fp16 AMP)."""
    model = unwrap_model(model)
    state = checkpoint_dict(
        _plain(model.state_dict(), "model_state"), provenance(cfg, model),
        epoch=None if epoch is None else int(epoch), it=None if it is None else int(it),
        optimizer_state=None if optimizer is None else _plain(optimizer.state_dict(), "optimizer_state"))
    if scaler is not None:
        state["scaler_state"] = _plain(scaler.state_dict(), "scaler_state")
    return state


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


def _numbered_files(ckpt_dir, pattern):
    try:
        names = os.listdir(ckpt_dir)
    except FileNotFoundError:
        return []
    found = []
    for name in names:
        match = pattern.match(name)
        path = os.path.join(ckpt_dir, name)
        if match and os.path.isfile(path):
            found.append((int(match.group(1)), os.path.getmtime(path), path))
    return sorted(found, reverse=True)


def checkpoint_files(ckpt_dir):
    """Paths of the checkpoint_epoch_<N>.pth files, newest (highest N, then latest mtime) first."""
    return [path for _, _, path in _numbered_files(ckpt_dir, _EPOCH_FILE)]


def mid_epoch_files(ckpt_dir):
    """Paths of the checkpoint_iter_<N>.pth files (written inside an epoch after iteration N of the run, N the
    `it` they hold), highest N first."""
    return [path for _, _, path in _numbered_files(ckpt_dir, _ITER_FILE)]


def mid_epoch_path(ckpt_dir, it):
    return os.path.join(os.fspath(ckpt_dir), f"checkpoint_iter_{int(it)}.pth")


def prune_mid_epoch(ckpt_dir, max_keep, up_to_it=None):
    """Delete the mid-epoch files beyond the `max_keep` newest, and with `up_to_it` those of iteration <= it
    (superseded by the epoch checkpoint written there). Returns the deleted paths."""
    removed = []
    for newer, (it, _, path) in enumerate(_numbered_files(ckpt_dir, _ITER_FILE)):
        if newer >= max_keep or (up_to_it is not None and it <= up_to_it):
            try:
                os.remove(path)
                removed.append(path)
            except FileNotFoundError:
                pass
    return removed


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


def _newest_loadable(paths, logger):
    for path in paths:
        try:
            return path, load_checkpoint(path)
        except (CheckpointError, OSError) as e:
            logger.warning("Skipping checkpoint that does not load: %s", e)
    return None, None


def find_resume_checkpoint(ckpt_dir, logger=None):
    """(path, state) of the checkpoint of `ckpt_dir` furthest on that loads, else (None, None): the newest
    checkpoint_epoch_<N>.pth that loads (highest N, then latest mtime) or the newest checkpoint_iter_<N>.pth
    that loads, whichever holds the later iteration (`it`; the epoch file on a tie). Unreadable files are
    skipped with a warning."""
    logger = logger or _LOG
    epoch_path, epoch_state = _newest_loadable(checkpoint_files(ckpt_dir), logger)
    iter_path, iter_state = _newest_loadable(mid_epoch_files(ckpt_dir), logger)
    if iter_state is not None and (epoch_state is None or int(iter_state.get("it") or 0) >
                                   int(epoch_state.get("it") or 0)):
        return iter_path, iter_state
    return epoch_path, epoch_state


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


def read_weights(filename):
    """(state dict, version) of a file holding a checkpoint's `model_state` or a bare state dict."""
    raw = _read(filename, "cpu")
    state = raw["model_state"] if isinstance(raw, dict) and "model_state" in raw else raw
    if not isinstance(state, dict):
        raise CheckpointError(os.fspath(filename), "holds neither 'model_state' nor a state dict")
    return state, raw.get("version") if state is not raw else None
