"""Interval estimates for the results records: Wilson for success counts, bootstrap for means.

Twenty trials are one draw: 11/20 has a binomial sd of about 2.2 successes, so every count
in a record carries its Wilson score interval (Wilson 1927; Brown, Cai & DasGupta 2001 show
it keeps close to its nominal coverage at small n, where the normal "Wald" interval does not
and can leave [0, 1]). Offline metrics are means over a handful of held-out episodes; their
interval is the percentile bootstrap over episodes (Efron & Tibshirani 1993, ch. 13).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

Z95 = 1.959963984540054  # standard normal quantile at 0.975
BOOTSTRAP_RESAMPLES = 2000


def wilson_interval(k: int, n: int, z: float = Z95) -> Optional[tuple[float, float]]:
    """Wilson score interval of a success rate k/n; None for n = 0."""
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return None
    p, z2 = k / n, z * z
    denom = 1 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    # At k = 0 or n the bound is 0 or 1 exactly; clip the rounding.
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_interval(values: Sequence[Optional[float]], rng: np.random.Generator,
                       level: float = 0.95, resamples: int = BOOTSTRAP_RESAMPLES
                       ) -> Optional[tuple[float, float]]:
    """Percentile bootstrap interval of the mean over `values` (None entries dropped)."""
    v = np.array([x for x in values if x is not None], float)  # (n,)
    if len(v) == 0:
        return None
    idx = rng.integers(0, len(v), size=(resamples, len(v)))  # (B, n) resampled episode indices
    means = v[idx].mean(axis=1)  # (B,)
    a = (1 - level) / 2
    lo, hi = np.quantile(means, [a, 1 - a])
    return float(lo), float(hi)


def intervals_separate(a: Optional[Sequence[float]], b: Optional[Sequence[float]]) -> Optional[bool]:
    """True when two intervals do not overlap; None when either is missing."""
    if a is None or b is None:
        return None
    return bool(a[1] < b[0] or b[1] < a[0])
