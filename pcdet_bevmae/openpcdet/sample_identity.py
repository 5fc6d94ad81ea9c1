"""Who a sample of a stock OpenPCDet dataset is, for the per-sample random streams of the masking steps.

Under `tools/train.py` every sample draws from streams seeded by (seed, epoch, index) (processor/sample_rng.py).
A stock OpenPCDet dataset hands its DataProcessor only a data dict, so for a BEV-MAE data config the bridge
records the identity around the dataset's `__getitem__`: the seed is DATA_CONFIG.SEED, the index is the one the
DataLoader asks for, and the epoch is, first found of:
- an `(epoch, index)` pair's (the project's samplers yield those);
- the one last given to `set_epoch`;
- index // frames under OpenPCDet's `--merge_all_iters_to_one_epoch`;
- else the full epochs this process group has served before the sample. OpenPCDet's `train_model` tells a
  dataset no epoch, but serves each rank exactly len(sampler) samples an epoch (ceil(frames / world size)
  under its DistributedSampler, frames without), so one counter shared by the DataLoader's workers gives it.
  A run resumed by OpenPCDet's train.py counts from its first resumed epoch (whose masks are then epoch 0's);
  `tools/train.py` resumes exactly.
While the sample is served, numpy's global state is seeded from its key (`host_numpy_seed`), so OpenPCDet's own
augmentation and point shuffle, which draw from it, follow the sample's stream as well. The masks (and the voxels
they are drawn from) then depend on neither the DataLoader workers nor the ranks, repeat under the same seed and
change with the epoch, as under `tools/train.py`.

A spawn-started worker unpickles the dataset into a fresh interpreter: unpickling its `SampleIdentity` wraps
the dataset class's `__getitem__` there too, and the served counter comes along (shared with the processes the
DataLoader starts; any other copy counts on its own).
"""
import math

import numpy as np
import torch

from ..backends.dist import world_size
from ..processor.sample_rng import STREAM_HOST_NUMPY, make_rng_key, seed_global_rngs
from ..schema import resolve

ATTR = "_bevmae_identity"
MAX_WORKERS = 256
_MARK = "__bevmae_identity_wrapped__"


class SampleIdentity:
    """Seed and current epoch of one dataset, and the key of the sample it is serving (None between samples)."""

    def __init__(self, dataset_cls, seed, world_size=1):
        self.dataset_cls, self.seed, self.world_size = dataset_cls, int(seed), int(world_size)
        self.epoch = None  # set by set_epoch; None: counted from the samples served
        # Samples served, one slot per DataLoader worker (the last for the main process), in shared memory: the
        # DataLoader hands its workers this tensor itself (forked or spawned), so they all count into it.
        self.served = torch.zeros(MAX_WORKERS + 1, dtype=torch.int64).share_memory_()
        self.current_key = None
        wrap_getitem(dataset_cls)

    def __getstate__(self):
        return {**self.__dict__, "current_key": None}

    def __setstate__(self, state):
        self.__dict__.update(state)
        wrap_getitem(self.dataset_cls)

    def counted_epoch(self, frames):
        """The epoch of the sample about to be served (and count it). Each slot has one writer, so no lock: an
        epoch serves len(sampler) samples and the next epoch's start waits for all of them, so during epoch e the
        total read here, this sample not yet in it, lies in [e, e + 1) epochs' worth whatever the others add."""
        worker = torch.utils.data.get_worker_info()
        slot = MAX_WORKERS if worker is None else worker.id
        if worker is not None and slot >= MAX_WORKERS:
            raise ValueError(f"bev_mae masking under OpenPCDet: at most {MAX_WORKERS} DataLoader workers")
        before = int(self.served.sum())
        self.served[slot] += 1
        return before // max(1, math.ceil(frames / self.world_size))


def attach(dataset, dataset_cfg):
    """Give a BEV-MAE dataset its identity (seed from DATA_CONFIG.SEED) and wrap its class's `__getitem__`."""
    seed = resolve("dataset", dataset_cfg if hasattr(dataset_cfg, "get") else None).SEED
    setattr(dataset, ATTR, SampleIdentity(type(dataset), seed, world_size=world_size()))


def set_epoch(dataset, epoch):
    """The epoch the next samples belong to; set it in the main process before the epoch's DataLoader iterator
    starts its workers (they take the dataset as it is then)."""
    identity = dataset.__dict__.get(ATTR)
    if identity is None:
        raise ValueError(f"{type(dataset).__name__} has no BEV-MAE sample identity: its DATA_PROCESSOR lists no "
                         "masking step")
    identity.epoch = int(epoch)


def current_key(dataset):
    """The (seed, epoch, index) key of the sample the dataset is serving, or None."""
    identity = dataset.__dict__.get(ATTR)
    return None if identity is None else identity.current_key


def host_numpy_seed(key):
    """The seed numpy's global state gets while a sample is served: OpenPCDet's own draws (augmentation, point
    shuffle, nuScenes sweeps) then come from the sample's stream too, and the state outside is restored after."""
    return np.random.SeedSequence([*key, STREAM_HOST_NUMPY]).generate_state(4)


def _epoch_and_frame(dataset, epoch, index):
    """OpenPCDet's merge_all_iters_to_one_epoch runs every epoch as one: index // frames is then the epoch."""
    infos = getattr(dataset, "infos", None)
    if getattr(dataset, "_merge_all_iters_to_one_epoch", False) and infos:
        return epoch + index // len(infos), index % len(infos)
    return epoch, index


def wrap_getitem(cls):
    """Idempotent: `cls.__getitem__` records the sample's key while it runs; datasets without an identity (every
    stock config) go straight to the original."""
    original = cls.__getitem__
    if getattr(original, _MARK, False):
        return

    def __getitem__(self, index):
        identity = self.__dict__.get(ATTR)
        if identity is None:
            return original(self, index)
        if identity.current_key is not None:  # a wrapped subclass method calling this one: its key stands
            return original(self, index[1] if isinstance(index, tuple) else index)
        if isinstance(index, tuple):
            epoch, index = index
        else:
            epoch = identity.epoch if identity.epoch is not None else identity.counted_epoch(len(self))
        identity.current_key = make_rng_key(identity.seed, *_epoch_and_frame(self, epoch, index))
        outside = np.random.get_state()
        seed_global_rngs(host_numpy_seed(identity.current_key), libraries=("numpy",))
        try:
            return original(self, index)
        finally:
            identity.current_key = None
            np.random.set_state(outside)

    setattr(__getitem__, _MARK, True)
    __getitem__.__wrapped__ = original
    cls.__getitem__ = __getitem__
