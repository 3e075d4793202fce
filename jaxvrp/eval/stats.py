"""Summary statistics of per-instance results: means with 95% confidence intervals."""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054  # the two-sided 95% quantile of the standard normal


def mean_ci(x) -> tuple[float, float]:
    """(mean, half-width of its 95% confidence interval) of a sample, the normal
    approximation z * s / sqrt(n) with s the sample standard deviation (ddof 1); the
    half-width is 0 for a single value. An empty sample raises `ValueError`."""
    x = np.asarray(x, np.float64).ravel()
    if x.size == 0:
        raise ValueError("mean_ci needs at least one value; got an empty sample")
    if x.size == 1:
        return float(x[0]), 0.0
    return float(x.mean()), float(Z95 * x.std(ddof=1) / math.sqrt(x.size))
