"""Make spconv 2.x correct and trainable on CPU tensors.

Four problems of spconv's CPU build, each patched here, once per process, when first needed: by the first CPU
forward of this package's models (`apply_for` at the start of their forward), and by the entry points that run
OpenPCDet's own modules (`apply`). Not on import: the patches replace spconv's functions and make one kernel
change torch's process-wide thread count, and a process that imports the package only to register it into
OpenPCDet, read a config or a checkpoint, or run spconv on CUDA keeps spconv and torch as they were
(tests/test_import_side_effects.py).

1. Backward ops ask torch for the current CUDA stream, which raises when no driver is present. The CPU kernels
   ignore the stream handle, so without CUDA they are handed 0.
2. The CPU scatter-add kernel of the gather-GEMM-scatter convolution (`SpconvOps.scatter_add_cpu`, used by the
   forward and the backward of every conv) races when more than one OpenMP thread runs: outputs and gradients
   then changed from call to call (index generation and gather do not race; each was checked alone). That one
   kernel runs single-threaded, torch's thread count restored afterwards; the GEMMs between keep all threads.
   The CPU gather / scatter kernels also read tensors as contiguous memory, so a transposed gradient arriving
   in a backward pass gave wrong results: the ops' tensor arguments are made contiguous first.
3. In eval mode a conv with a bias passes the bias to a fused kernel that only exists on CUDA
   ("cpu don't support act and bias"). On CPU tensors the bias is added after the conv, as in training.
4. Under autocast spconv's autograd functions cast their inputs to fp16 and run outside autocast, but only for
   CUDA. Under CPU autocast the `torch.mm` inside them returned the autocast dtype while the rest of the op
   stayed fp32, and spconv has no bf16 kernels. On CPU tensors they now do what they do on CUDA: inputs cast
   to fp16 under fp16 autocast (CUDA's dtypes exactly) and to fp32 under bf16 autocast, then run outside
   autocast.
"""
import functools
import importlib

import torch

_STREAM_MODULES = ("spconv.pytorch.ops", "spconv.pytorch.utils", "spconv.pytorch.hash")
_applied = False


def _cpu_stream():
    return 0


def _on_cpu(args, kwargs):
    for value in (*args, *kwargs.values()):
        if isinstance(value, torch.Tensor):
            return not value.is_cuda
    return True


def _contiguous(value):
    return value.contiguous() if isinstance(value, torch.Tensor) else value


def _contiguous_on_cpu(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if not _on_cpu(args, kwargs):
            return fn(*args, **kwargs)
        return fn(*map(_contiguous, args), **{k: _contiguous(v) for k, v in kwargs.items()})
    return wrapper


def _single_threaded(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        threads = torch.get_num_threads()
        if threads == 1:
            return fn(*args, **kwargs)
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(threads)
    return wrapper


class _SerialScatterOps:
    """spconv's SpconvOps as `spconv.pytorch.ops` sees it, with the racing CPU scatter-add made single-threaded."""

    def __init__(self, ops_class):
        self._ops = ops_class
        self.scatter_add_cpu = _single_threaded(ops_class.scatter_add_cpu)

    def __getattr__(self, name):
        return getattr(self._ops, name)


def _cpu_autocast_forward(forward):
    @functools.wraps(forward)
    def wrapper(ctx, *args, **kwargs):
        if not torch.is_autocast_enabled("cpu") or not _on_cpu(args, kwargs):
            return forward(ctx, *args, **kwargs)
        dtype = torch.float16 if torch.get_autocast_dtype("cpu") == torch.float16 else torch.float32

        def cast(value):
            return value.to(dtype) if isinstance(value, torch.Tensor) and value.is_floating_point() else value
        with torch.autocast("cpu", enabled=False):
            return forward(ctx, *map(cast, args), **{k: cast(v) for k, v in kwargs.items()})
    return wrapper


def _patch_cpu_autocast(functional):
    for value in vars(functional).values():
        if isinstance(value, type) and issubclass(value, torch.autograd.Function) \
                and value.__module__ == functional.__name__:
            value.forward = staticmethod(_cpu_autocast_forward(value.forward))


def _patch_stream():
    if torch.cuda.is_available():
        return
    for name in _STREAM_MODULES:
        try:
            module = importlib.import_module(name)
        except ImportError:
            continue
        if hasattr(module, "get_current_stream"):
            module.get_current_stream = _cpu_stream


def _patch_threads(ops):
    for name in dir(ops):
        fn = getattr(ops, name)
        if callable(fn) and getattr(fn, "__module__", None) == ops.__name__ and not isinstance(fn, type):
            setattr(ops, name, _contiguous_on_cpu(fn))
    if hasattr(ops, "SpconvOps"):
        ops.SpconvOps = _SerialScatterOps(ops.SpconvOps)


def _patch_eval_bias(conv_module):
    base = conv_module.SparseConvolution
    original = base._conv_forward

    @functools.wraps(original)
    def conv_forward(self, training, input, weight, bias, *args, **kwargs):
        if not training and bias is not None and not input.features.is_cuda:
            training = True
        return original(self, training, input, weight, bias, *args, **kwargs)

    base._conv_forward = conv_forward


def apply_for(tensor):
    """`apply()` when `tensor` is on the CPU; once applied, a flag check only."""
    if not _applied and not tensor.is_cuda:
        apply()


def apply():
    """Idempotent."""
    global _applied
    if _applied:
        return
    try:
        from spconv.pytorch import conv, functional, ops
    except ImportError:
        return
    _patch_stream()
    _patch_threads(ops)
    _patch_eval_bias(conv)
    _patch_cpu_autocast(functional)
    _applied = True
