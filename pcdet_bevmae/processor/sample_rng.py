"""Per-sample random streams.

Every random draw of a sample (augmentation, shuffling, the mask) comes from a generator seeded with
(base seed, epoch, sample index, stream). The result does not depend on how samples are spread over
DataLoader workers or ranks, and a run repeats exactly under the same seed.
"""
import numpy as np

RNG_KEY = "sample_rng_key"

STREAM_AUGMENT = 0
STREAM_SHUFFLE = 1
STREAM_MASK = 2
STREAM_REPLACE = 3


def make_rng_key(seed, epoch, index):
    return (int(seed), int(epoch), int(index))


def sample_rng(data_dict, stream):
    key = data_dict.get(RNG_KEY) if data_dict is not None else None
    if key is None:
        # Outside our datasets (e.g. a plain OpenPCDet dataset) fall back to numpy's global state.
        return np.random.default_rng(np.random.randint(0, 2**31 - 1))
    return np.random.default_rng([*key, stream])
