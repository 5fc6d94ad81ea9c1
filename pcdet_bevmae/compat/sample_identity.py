"""Who a sample of a stock OpenPCDet dataset is, for the per-sample random streams of the masking steps.

Under `tools/train.py` every sample draws from streams seeded by (seed, epoch, index) (processor/sample_rng.py).
A stock OpenPCDet dataset hands its DataProcessor only a data dict, so for a BEV-MAE data config the bridge
records the identity around the dataset's `__getitem__`: the seed is DATA_CONFIG.SEED, the index is the one the
DataLoader asks for, and the epoch is an `(epoch, index)` pair's (the project's samplers yield those), index //
frames under OpenPCDet's `--merge_all_iters_to_one_epoch`, or else the one last given to `set_epoch` (OpenPCDet's
`train_model` tells a dataset no epoch: without a call, every epoch draws epoch 0's masks). The masks then depend
on neither the DataLoader workers nor the ranks and repeat under the same seed, as under `tools/train.py`.

A spawn-started worker unpickles the dataset into a fresh interpreter: unpickling its `SampleIdentity` wraps
the dataset class's `__getitem__` there too.
"""
from ..defaults import DATA_DEFAULTS
from ..processor.sample_rng import make_rng_key

ATTR = "_bevmae_identity"
_MARK = "__bevmae_identity_wrapped__"


class SampleIdentity:
    """Seed and current epoch of one dataset, and the key of the sample it is serving (None between samples)."""

    def __init__(self, dataset_cls, seed, epoch=0):
        self.dataset_cls, self.seed, self.epoch = dataset_cls, int(seed), int(epoch)
        self.current_key = None
        wrap_getitem(dataset_cls)

    def __getstate__(self):
        return {**self.__dict__, "current_key": None}

    def __setstate__(self, state):
        self.__dict__.update(state)
        wrap_getitem(self.dataset_cls)


def attach(dataset, dataset_cfg):
    """Give a BEV-MAE dataset its identity (seed from DATA_CONFIG.SEED) and wrap its class's `__getitem__`."""
    seed = dataset_cfg.get("SEED", DATA_DEFAULTS["SEED"]) if hasattr(dataset_cfg, "get") else DATA_DEFAULTS["SEED"]
    setattr(dataset, ATTR, SampleIdentity(type(dataset), seed))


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
        epoch, index = index if isinstance(index, tuple) else (identity.epoch, index)
        if identity.current_key is not None:  # a wrapped subclass method calling this one: its key stands
            return original(self, index)
        identity.current_key = make_rng_key(identity.seed, *_epoch_and_frame(self, epoch, index))
        try:
            return original(self, index)
        finally:
            identity.current_key = None

    setattr(__getitem__, _MARK, True)
    __getitem__.__wrapped__ = original
    cls.__getitem__ = __getitem__
