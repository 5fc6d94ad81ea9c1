"""Summaries over seeds: the mean, its standard deviation and 95 % t-interval, and the paired difference of two
inits. NaNs (a class without true boxes) are left out."""
import math

import numpy as np

# Two-sided 95 % quantiles of Student's t, t_{0.975, df}, df = 1..30 (beyond: the normal limit is within 2 %).
T975 = (12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281, 2.2010, 2.1788, 2.1604,
        2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860, 2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555,
        2.0518, 2.0484, 2.0452, 2.0423)


def t975(df):
    if df < 1:
        return float("nan")
    if df <= len(T975):
        return T975[df - 1]
    try:
        from scipy.stats import t

        return float(t.ppf(0.975, df))
    except ImportError:
        return 1.95996 + 2.37 / df  # within 1e-3 of the t quantile for df > 30


def finite(values):
    """float64 [N] of `values` without their NaNs."""
    v = np.asarray(values, dtype=np.float64)
    return v[~np.isnan(v)]


def nan_mean(values):
    """The mean of the values that are not NaN (NaN when none is)."""
    v = finite(values)
    return float(v.mean()) if len(v) else float("nan")


def mean_interval(values):
    """(mean, sd, low, high): the mean over seeds and its 95 % t-interval (sd 0 and nan bounds for a single value,
    all nan for none)."""
    v = finite(values)
    if len(v) == 0:
        return float("nan"), float("nan"), float("nan"), float("nan")
    mean = float(v.mean())
    if len(v) < 2:
        return mean, 0.0, float("nan"), float("nan")
    sd = float(v.std(ddof=1))
    half = t975(len(v) - 1) * sd / math.sqrt(len(v))
    return mean, sd, mean - half, mean + half


def paired_interval(a, b):
    """The paired difference a - b over seeds (same seed, same frames, same order): (mean, sd, low, high)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired values need the same seeds: {a.shape} vs {b.shape}")
    return mean_interval(a - b)
