"""Per-sample random streams.

Every random draw of a sample (augmentation, shuffling, the mask) comes from a generator seeded with
(base seed, epoch, sample index, stream). The result does not depend on how samples are spread over
DataLoader workers or ranks, and a run repeats exactly under the same seed. Every stream id of the package is
defined here; the numbers are part of a run's reproducibility, so an id never changes once a run depends on it.
"""
from dataclasses import dataclass, replace

import numpy as np

RNG_KEY = "sample_rng_key"

STREAM_AUGMENT = 0
STREAM_SHUFFLE = 1
STREAM_MASK = 2
STREAM_REPLACE = 3  # the frame replacing a bad one (with the attempt number)
STREAM_HOST_NUMPY = 4  # numpy's global state while the OpenPCDet bridge serves a sample (openpcdet/sample_identity.py)
STREAM_SWEEPS = 101  # the nuScenes sweep subset
STREAM_SOURCES = 102  # CombinedDataset: the per-epoch permutation of a source's frames
STREAM_SOURCE_SWEEPS = 103  # CombinedDataset: a source's sweep subset

# The stream a reader draws instead when it is a source of a CombinedDataset.
SOURCE_STREAMS = {STREAM_SWEEPS: STREAM_SOURCE_SWEEPS}


def seed_global_rngs(seed, libraries=("random", "numpy", "torch")):
    """Seed the process-wide generators of `libraries` (Python's `random`, numpy's legacy global state, torch's
    default generator) with `seed`: the one place a global seed is set. Per-sample draws never use these."""
    if "random" in libraries:
        import random

        random.seed(seed)
    if "numpy" in libraries:
        np.random.seed(seed)
    if "torch" in libraries:
        import torch

        torch.manual_seed(seed)


def make_rng_key(seed, epoch, index):
    return (int(seed), int(epoch), int(index))


def sample_rng(data_dict, stream):
    key = data_dict.get(RNG_KEY) if data_dict is not None else None
    if key is None:
        # Outside our datasets (e.g. a plain OpenPCDet dataset) fall back to numpy's global state.
        return np.random.default_rng(np.random.randint(0, 2**31 - 1))
    return np.random.default_rng([*key, stream])


@dataclass(frozen=True)
class SampleContext:
    """Who a sample is (run seed, epoch, index of the dataset that serves it) and the random streams it draws.

    `source` marks the context a CombinedDataset hands its sources: same seed, epoch and (combined) index, with
    the reader streams of SOURCE_STREAMS moved to their own ids.
    """
    seed: int
    epoch: int
    index: int
    source: bool = False

    @property
    def key(self):
        """The RNG_KEY of the sample's data dict, read back by `sample_rng`."""
        return make_rng_key(self.seed, self.epoch, self.index)

    def rng(self, stream, *extra):
        if self.source:
            stream = SOURCE_STREAMS.get(stream, stream)
        return np.random.default_rng([*self.key, stream, *extra])

    def for_source(self):
        return replace(self, source=True)
