"""An epoch's place, for checkpoints written inside it and for resuming from one (docs/preemption.md).

A mid-epoch checkpoint is an epoch checkpoint's content (`checkpoint.checkpoint_state`, with `epoch` the number
of whole epochs done, as OpenPCDet counts, and `it` the run's iteration) plus `resume_state`:
- `epoch_iter`, `iters_per_epoch`: iterations of the running epoch done, and its length;
- `world_size`, `batch_per_rank`: the run's layout when it was written;
- `sampler`: the epoch, every rank's order ([world size, per rank] tensor) and the samples each rank read;
- `rng`: per rank, python's, numpy's, torch's and (with CUDA) the GPU's random state;
- `losses`, `bad_samples`, `in_a_row`: rank 0's losses of the epoch so far, the bad-scan counts over all ranks,
  the non-finite losses in a row.
"""
import random
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..backends.dist import barrier, gather_objects, sum_over_ranks
from ..checkpoints.files import checkpoint_state, mid_epoch_path, prune_mid_epoch, save_checkpoint
from .preemption import Keeper, Preempted


def rng_state():
    """This process's random states as plain values and tensors (a weights-only checkpoint holds them)."""
    numpy_state = np.random.get_state(legacy=False)
    state = {"python": random.getstate(), "torch": torch.get_rng_state(),
             "numpy": {"key": torch.from_numpy(numpy_state["state"]["key"].astype(np.int64)),
                       "pos": int(numpy_state["state"]["pos"]), "has_gauss": int(numpy_state["has_gauss"]),
                       "gauss": float(numpy_state["gauss"])}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state):
    random.setstate(tuple(v if not isinstance(v, list) else tuple(v) for v in state["python"]))
    torch.set_rng_state(state["torch"])
    saved = state["numpy"]
    np.random.set_state(("MT19937", saved["key"].numpy().astype(np.uint32), saved["pos"], saved["has_gauss"],
                         saved["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


@dataclass
class Position:
    """A mid-epoch checkpoint's place: `epoch` (0-based, the running one), its `resume_state`."""
    epoch: int
    state: dict

    @classmethod
    def of(cls, checkpoint):
        """The position of a loaded checkpoint, or None for an epoch-end one."""
        resume_state = checkpoint.get("resume_state")
        return None if resume_state is None else cls(int(checkpoint["epoch"]), resume_state)


@dataclass
class EpochProgress:
    """Where the running epoch stands; after each iteration, the vote and the checkpoints inside the epoch.

    Built at the start of each epoch (after `sampler.set_epoch`); with `resumed`, the epoch continues from that
    position: the sampler reads on from it, the counters and losses are those of the checkpoint, and `started`
    (called once the epoch's iterator exists) restores the random states."""
    run: Any                  # trainer._Run: model, optimizer, scaler, cfg, sampler, loader, device, rank, ...
    keeper: Keeper
    epoch: int
    epoch_end_saves: bool
    resumed: Position = None
    losses: list = field(default_factory=list)
    start_iter: int = 0
    done: int = 0
    stop_ranks: list = field(default_factory=list)

    def __post_init__(self):
        if self.resumed is not None:
            self._resume(self.resumed.state)
        self.epoch_len = self.start_iter + len(self.run.loader)

    def _resume(self, state):
        run = self.run
        if int(state["iters_per_epoch"]) != len(run.loader) or int(state["world_size"]) != run.world_size:
            run.logger.warning(f"the checkpoint was written by {state['world_size']} rank(s) with "
                               f"{state['iters_per_epoch']} iterations an epoch, this run has {run.world_size} and "
                               f"{len(run.loader)}: the epoch goes on with the samples no rank has read yet, but "
                               "the run is no longer the uninterrupted one")
        run.sampler.resume(state["sampler"])
        self.start_iter = int(state["epoch_iter"])
        self.losses = list(state["losses"]) if run.rank == 0 else []
        if run.rank == 0:
            counts = state["bad_samples"]
            run.bad_monitor.seen, run.bad_monitor.bad = int(counts["seen"]), list(counts["bad"])
            run.bad_monitor.nonfinite_points = int(counts["nonfinite_points"])
        run.stats["in_a_row"] = int(state["in_a_row"])

    def started(self):
        if self.resumed is None:
            return
        states = self.resumed.state["rng"]
        if self.run.rank < len(states):
            set_rng_state(states[self.run.rank])

    def after_iteration(self, it):
        """The vote of this iteration; writes a checkpoint when it is due or the run stops, and raises
        Preempted on every rank once the stop checkpoint is on disk (at an epoch end whose checkpoint is due,
        the epoch finishes first: `stop_ranks` is set and train_model stops after writing it)."""
        self.done += 1
        run = self.run
        epoch_iter = self.start_iter + self.done
        at_epoch_end = epoch_iter >= self.epoch_len and self.epoch_end_saves
        stop_ranks, save = self.keeper.vote(it, run.device, run.rank, epoch_end_saves=at_epoch_end)
        path = self.save(it, epoch_iter) if save else None
        if stop_ranks and at_epoch_end:
            self.stop_ranks = stop_ranks
        elif stop_ranks:
            barrier()
            raise Preempted(path, stop_ranks, self.epoch, it)

    def resume_state(self, epoch_iter):
        """Every rank calls it (it gathers); rank 0's return value is the one written."""
        run = self.run
        monitor = run.bad_monitor
        seen, nonfinite = sum_over_ranks([monitor.seen, monitor.nonfinite_points], run.device)
        bad = [message for messages in gather_objects(list(monitor.bad)) for message in messages]
        consumed = self.done * run.loader.batch_size
        return {"epoch_iter": int(epoch_iter), "iters_per_epoch": int(self.epoch_len), "world_size": run.world_size,
                "batch_per_rank": int(run.loader.batch_size), "sampler": run.sampler.position(consumed),
                "rng": gather_objects(rng_state()), "losses": [float(v) for v in self.losses],
                "bad_samples": {"seen": int(seen), "bad": bad, "nonfinite_points": int(nonfinite)},
                "in_a_row": int(run.stats["in_a_row"])}

    def save(self, it, epoch_iter):
        """Every rank calls it; rank 0 writes checkpoint_iter_<it>.pth and keeps the newest max_keep of them."""
        run = self.run
        resume_state = self.resume_state(epoch_iter)
        path = mid_epoch_path(run.ckpt_dir, it)
        if run.rank == 0:
            state = checkpoint_state(run.model, run.optimizer, self.epoch, it, cfg=run.cfg, scaler=run.scaler)
            state["resume_state"] = resume_state
            save_checkpoint(state, path)
            prune_mid_epoch(run.ckpt_dir, self.keeper.max_keep)
            run.logger.info(f"saved {path} (epoch {self.epoch + 1}, iteration {epoch_iter} of {self.epoch_len})")
        self.keeper.saved()
        return path
