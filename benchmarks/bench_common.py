"""Helpers every benchmark script shares: a pinned thread count, a warning when the machine is busy,
min / median / max, the peak memory of a call (RSS on CPU, allocated memory on CUDA), and a part of a
DataProcessor's queue run on its own (to time the steps apart).

    from bench_common import pin_threads, load_warning, spread, Meter, run_processor_steps
"""
import ctypes
import os
import time
import weakref

import numpy as np

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
DEFAULT_THREADS = 2


def add_threads_arg(parser, default=DEFAULT_THREADS):
    parser.add_argument("--threads", type=int, default=default,
                        help=f"CPU threads of every timed process (OMP_NUM_THREADS and torch), default {default}")


def thread_env(threads, env=None):
    """A copy of `env` (default: this process's) with the OpenMP / BLAS thread variables set, for children."""
    env = dict(os.environ if env is None else env)
    for var in THREAD_VARS:
        env[var] = str(threads)
    return env


def pin_threads(threads):
    """Set the thread variables and torch's intra-op thread count in this process; returns the count torch
    reports (call it before any parallel torch work)."""
    os.environ.update(thread_env(threads, {}))
    import torch
    torch.set_num_threads(threads)
    return torch.get_num_threads()


def load_warning():
    """A warning line when the 1-minute load average exceeds the core count, else None."""
    try:
        load = os.getloadavg()[0]
    except OSError:
        return None
    cores = os.cpu_count() or 1
    if load <= cores:
        return None
    return (f"WARNING: load average {load:.2f} exceeds the {cores} cores: other work competes for the CPU, so "
            "these numbers are not comparable with a quiet machine's")


def spread(values):
    """(median, min, max) of a non-empty sequence; (nan, nan, nan) for an empty one."""
    values = [float(v) for v in values]
    if not values:
        return float("nan"), float("nan"), float("nan")
    return float(np.median(values)), min(values), max(values)


def ratio(num, den):
    """num / den, or None when either is missing or den is not positive."""
    if num is None or den is None or not den > 0 or num != num:
        return None
    return num / den


def proc_status_bytes(field):
    """A memory figure of this process from /proc/self/status: VmRSS (now) or VmHWM (peak); 0 if unknown."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def reset_peak_rss():
    """Hand freed heap memory back to the OS, then restart the kernel's peak-RSS counter (VmHWM)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


class Meter:
    """Times calls and tracks memory on `device` (a torch.device):

    - `seconds, growth = meter(fn)`: wall time of fn() and its peak memory above what was in use before it
      (RSS on CPU, allocated bytes on CUDA, synchronized);
    - `meter.process_peak`: the process's peak over its whole life so far (VmHWM on CPU, max allocated on CUDA),
      kept across the per-call counter resets;
    - `meter.time(fn)`: the wall time alone. Measuring memory on CPU hands the freed heap back to the OS first,
      so the call then pays page faults a training loop does not: time and memory are best taken in separate calls.
    """

    def __init__(self, device):
        self.device = device
        self.cuda = getattr(device, "type", str(device)) == "cuda"
        self._peak = 0

    def time(self, fn):
        import torch
        if self.cuda:
            torch.cuda.synchronize(self.device)
        start = time.perf_counter()
        fn()
        if self.cuda:
            torch.cuda.synchronize(self.device)
        return time.perf_counter() - start

    def _read_peak(self):
        if self.cuda:
            import torch
            return torch.cuda.max_memory_allocated(self.device)
        return proc_status_bytes("VmHWM")

    @property
    def process_peak(self):
        return max(self._peak, self._read_peak())

    def __call__(self, fn):
        import torch
        self._peak = max(self._peak, self._read_peak())
        if self.cuda:
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            base = torch.cuda.memory_allocated(self.device)
        else:
            reset_peak_rss()
            base = proc_status_bytes("VmRSS")
        seconds = self.time(fn)
        peak = self._read_peak()
        self._peak = max(self._peak, peak)
        return seconds, max(peak - base, 0)


def tensor_peak(fn):
    """Runs fn() and returns the peak bytes held at once by the tensor storages it created: on CPU the twin of
    CUDA's max_memory_allocated growth, exact and repeatable (RSS also holds what the heap allocator keeps).
    Every op is seen by a TorchDispatchMode (backward and spconv's index buffers included), so fn runs slower:
    do not time the same call."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils._pytree import tree_flatten
    import torch

    class _Live(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.sizes, self.now, self.peak = {}, 0, 0

        def _freed(self, key):
            self.now -= self.sizes.pop(key, 0)

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            inputs = {t.untyped_storage().data_ptr() for t in tree_flatten((args, kwargs))[0]
                      if isinstance(t, torch.Tensor) and t.layout == torch.strided}
            for t in tree_flatten(out)[0]:
                if not isinstance(t, torch.Tensor) or t.layout != torch.strided:
                    continue
                storage = t.untyped_storage()
                key = storage.data_ptr()
                if key in self.sizes or key in inputs or storage.nbytes() == 0:   # views and in-place results
                    continue
                self.sizes[key] = storage.nbytes()
                self.now += storage.nbytes()
                weakref.finalize(storage, self._freed, key)
                self.peak = max(self.peak, self.now)
            return out

    live = _Live()
    with live:
        fn()
    return live.peak


def step_names(processor):
    """The names of a DataProcessor's steps, in queue order (each step is a partial of the named function)."""
    return [step.func.__name__ for step in processor.data_processor_queue]


def run_processor_steps(processor, data_dict, start=None, stop_before=None):
    """Run a DataProcessor's steps from `start` (a step name, included; default the first) up to `stop_before`
    (excluded; default: to the end)."""
    names = step_names(processor)

    def position(name, default):
        if name is None:
            return default
        if name not in names:
            raise ValueError(f"DATA_PROCESSOR has no step {name!r}; its steps: {names}")
        return names.index(name)

    for step in processor.data_processor_queue[position(start, 0):position(stop_before, len(names))]:
        data_dict = step(data_dict=data_dict)
    return data_dict
