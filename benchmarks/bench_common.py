"""Helpers every benchmark script shares: a pinned thread count, a warning when the machine is busy,
min / median / max, and the peak memory of a call (RSS on CPU, allocated memory on CUDA).

    from bench_common import pin_threads, load_warning, spread, Meter
"""
import ctypes
import os
import time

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
        start = time.perf_counter()
        fn()
        if self.cuda:
            torch.cuda.synchronize(self.device)
        seconds = time.perf_counter() - start
        peak = self._read_peak()
        self._peak = max(self._peak, peak)
        return seconds, max(peak - base, 0)
