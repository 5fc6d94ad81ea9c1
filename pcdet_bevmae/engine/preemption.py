"""Stopping a run so that it can be restarted, and checkpoints inside an epoch (docs/preemption.md).

A stop signal (SIGTERM and SIGUSR1 by default: slurm's preemption and its warning before the time limit) only
sets a flag. After each iteration the ranks vote (one all-reduce, `dist.flags_by_rank`) on two things: whether
any rank got a stop signal, and whether a mid-epoch checkpoint is due by the clock (rank 0's). A signal that
reaches one rank thus stops every rank after the same step. Rank 0 then writes one checkpoint, every rank waits
for it, and the process exits with RESTART_EXIT_CODE.
"""
import signal
import threading
import time

from ..backends.dist import flags_by_rank

# sysexits.h's EX_TEMPFAIL, "a temporary failure; retry later": not 0 (the run is not finished), not 1 (a training
# error), not 2 (a usage error), not 128 + N (killed by signal N). torchrun restarts on any non-zero exit while
# --max-restarts allow; tools/scripts/slurm_train.sh requeues on this code only.
RESTART_EXIT_CODE = 75
DEFAULT_STOP_SIGNALS = "SIGTERM,SIGUSR1"


def add_flags(parser):
    """tools/train.py's flags for mid-epoch checkpoints and stop signals."""
    parser.add_argument("--ckpt_save_iters", type=int, default=0,
                        help="also write a checkpoint every N iterations inside an epoch (0: only at epoch ends); "
                             "at most --max_ckpt_save_num of them are kept")
    parser.add_argument("--ckpt_save_minutes", type=float, default=0.0,
                        help="also write a mid-epoch checkpoint when this many minutes passed since the last one")
    parser.add_argument("--stop_signals", type=str, default=DEFAULT_STOP_SIGNALS,
                        help="signals that make every rank finish its step, write a checkpoint and exit "
                             f"{RESTART_EXIT_CODE} (restart me); 'none' leaves signals alone")
    return parser


def parse_signals(text):
    """'SIGTERM,SIGUSR1' (or 'TERM,usr1', or numbers) -> (signal numbers); 'none' or '' -> ()."""
    if text is None or text.strip().lower() in ("", "none"):
        return ()
    found = []
    for item in text.split(","):
        name = item.strip().upper()
        if name.isdigit():
            found.append(signal.Signals(int(name)))
            continue
        name = name if name.startswith("SIG") else "SIG" + name
        if name in ("SIGKILL", "SIGSTOP") or not hasattr(signal.Signals, name):
            raise ValueError(f"--stop_signals: {item.strip()!r} is not a signal a process can handle")
        found.append(signal.Signals[name])
    return tuple(dict.fromkeys(found))


class StopSignals:
    """Handlers that only note a stop signal; `install` keeps the previous handlers for `uninstall`."""

    def __init__(self, signals=()):
        self.signals = tuple(signals)
        self.received = []
        self._previous = {}

    def install(self):
        if threading.current_thread() is threading.main_thread():  # signal.signal works there only
            for signum in self.signals:
                self._previous[signum] = signal.signal(signum, self._note)
        return self

    def uninstall(self):
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def ignore(self):
        """Ignore the stop signals from now on: for a process that has stopped and exits. Python resets handlers
        of its own to the default at exit, so a launcher's SIGTERM to a rank still shutting down (torchrun sends
        one once another rank has exited) would otherwise turn its exit code 75 into a death by SIGTERM."""
        if threading.current_thread() is threading.main_thread():
            for signum in self.signals:
                signal.signal(signum, signal.SIG_IGN)

    def _note(self, signum, frame):
        self.received.append(signal.Signals(signum).name)

    @property
    def pending(self):
        return bool(self.received)


class Preempted(Exception):
    """Raised on every rank once the stop checkpoint is on disk."""

    def __init__(self, path, ranks, epoch, it):
        """`epoch`: the running epoch, 0-based (said 1-based, as the log's epoch lines)."""
        super().__init__(f"stopped for a restart after iteration {it} (epoch {epoch + 1}), on a stop signal to "
                         f"rank(s) {ranks}; checkpoint {path}")
        self.path, self.ranks = path, ranks


class Keeper:
    """Decides, the same on every rank, when to write a mid-epoch checkpoint and when to stop.

    `every_iters`: after every iteration `it` divisible by it; `every_seconds`: once that long passed since the
    last checkpoint, by rank 0's clock. `vote` is the one all-reduce per iteration (none when nothing is asked:
    no interval and no signals)."""

    def __init__(self, signals=None, every_iters=0, every_seconds=0.0, max_keep=30, clock=time.monotonic):
        self.signals = signals if signals is not None else StopSignals()
        self.every_iters, self.every_seconds = int(every_iters or 0), float(every_seconds or 0.0)
        self.max_keep = max_keep
        self.clock = clock
        self.last_save = clock()

    @property
    def active(self):
        return bool(self.signals.signals or self.every_iters or self.every_seconds)

    def vote(self, it, device, rank, epoch_end_saves=False):
        """(ranks that got a stop signal, whether to write a mid-epoch checkpoint now). `epoch_end_saves`: this
        iteration ends an epoch whose checkpoint is written anyway."""
        if not self.active:
            return [], False
        late = rank == 0 and self.every_seconds > 0 and self.clock() - self.last_save >= self.every_seconds
        stop_ranks, late_ranks = flags_by_rank([self.signals.pending, late], device)
        due = bool(late_ranks) or (self.every_iters > 0 and it % self.every_iters == 0)
        return stop_ranks, (due or bool(stop_ranks)) and not epoch_end_saves

    def saved(self):
        self.last_save = self.clock()
