"""The pre-training sampler: DistributedSampler's order, with (epoch, index) items and a resumable position.

An epoch's order is DistributedSampler's (a permutation seeded with seed + epoch, padded to a multiple of the
world size by repeating its start; rank r reads every W-th entry from r). `position` says where an epoch stands
for a checkpoint, `resume` continues an epoch from one: the rest of the same order, so the same batches follow.
"""
import math
import signal

import torch
from torch.utils.data import DistributedSampler

from ..processor.sample_rng import seed_global_rngs


def _pad(order, size):
    """`order` repeated from its start up to `size` entries (DistributedSampler's padding)."""
    order = list(order)
    if not order:
        return order
    while len(order) < size:
        order += order[:size - len(order)]
    return order


def _split(order, world_size):
    """[world size, per rank] int64 tensor of `order` (a length divisible by the world size), rank r's row its
    entries r, r + W, ..."""
    return torch.tensor(order, dtype=torch.int64).reshape(-1, world_size).t().contiguous()


class EpochDistributedSampler(DistributedSampler):
    """DistributedSampler that yields (epoch, index), so each sample's random draws know the epoch even in
    persistent workers, and that can start an epoch part-way through (`resume`)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._resumed = None   # the plan of a resumed epoch (see _plan)

    def epoch_order(self):
        """The current epoch's order over all ranks, padded (or cut, with drop_last) to total_size."""
        n = len(self.dataset)
        if self.shuffle:
            generator = torch.Generator()
            generator.manual_seed(self.seed + self.epoch)
            order = torch.randperm(n, generator=generator).tolist()
        else:
            order = list(range(n))
        return order[:self.total_size] if self.drop_last else _pad(order, self.total_size)

    def _plan(self):
        """{"epoch", "order": [W, per rank] tensor, "real": entries of the order that are not padding,
        "start": entries of each row already read}."""
        if self._resumed is not None and self._resumed["epoch"] == self.epoch:
            return self._resumed
        real = self.total_size if self.drop_last else len(self.dataset)
        return {"epoch": self.epoch, "order": _split(self.epoch_order(), self.num_replicas), "real": real,
                "start": 0}

    def __iter__(self):
        plan = self._plan()
        return ((plan["epoch"], index) for index in plan["order"][self.rank, plan["start"]:].tolist())

    def __len__(self):
        plan = self._resumed
        if plan is not None and plan["epoch"] == self.epoch:
            return plan["order"].shape[1] - plan["start"]
        return self.num_samples

    def position(self, consumed):
        """Where the epoch stands once every rank has read `consumed` more samples of this pass (the iterator
        begun by the last `iter`): plain values and one int64 tensor, for a weights-only checkpoint."""
        plan = self._plan()
        start = min(plan["start"] + int(consumed), plan["order"].shape[1])
        return {"epoch": int(plan["epoch"]), "dataset_len": len(self.dataset), "order": plan["order"].clone(),
                "real": int(plan["real"]), "consumed": start}

    def resume(self, position):
        """Continue epoch position["epoch"] where `position` stands (the epoch takes effect with `set_epoch`).

        With the world size the position was written with, each rank reads the rest of its own row: the batches
        of the uninterrupted run. With another world size the entries no rank has read are split anew over the
        ranks (none left out, none read twice); the batches then differ from the uninterrupted run's."""
        if int(position["dataset_len"]) != len(self.dataset):
            raise ValueError(f"the checkpoint's epoch ran over {position['dataset_len']} samples, the dataset now "
                             f"has {len(self.dataset)}: a mid-epoch resume needs the same samples")
        order, consumed = position["order"], int(position["consumed"])
        if order.shape[0] == self.num_replicas:
            self._resumed = {"epoch": int(position["epoch"]), "order": order, "real": int(position["real"]),
                             "start": consumed}
            return
        read = consumed * order.shape[0]
        rest = order.t().reshape(-1)[read:int(position["real"])].tolist() if read < position["real"] else []
        padded = _pad(rest, math.ceil(len(rest) / self.num_replicas) * self.num_replicas)
        split = _split(padded, self.num_replicas) if padded else torch.zeros(self.num_replicas, 0, dtype=torch.int64)
        self._resumed = {"epoch": int(position["epoch"]), "order": split, "real": len(rest), "start": 0}


def worker_init(worker_id, seed, ignore_signals=()):
    """DataLoader worker start-up: numpy's and torch's global seeds, and the stop signals ignored (the main
    process finishes its step and then ends its workers; slurm signals every process of a task)."""
    seed_global_rngs(seed + worker_id, libraries=("numpy", "torch"))
    for signum in ignore_signals:
        signal.signal(signum, signal.SIG_IGN)
