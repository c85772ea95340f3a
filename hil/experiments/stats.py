"""Confidence intervals for sweep results (Student t, as the paper reports)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import stats


@dataclass(frozen=True)
class MeanCI:
    n: int
    mean: float          # nan when n == 0
    half_width: float    # nan when n < 2

    @property
    def low(self) -> float:
        return self.mean - self.half_width

    @property
    def high(self) -> float:
        return self.mean + self.half_width


def mean_ci(values: Sequence[float], confidence: float = 0.95) -> MeanCI:
    """Mean and the half-width of its t-distribution confidence interval."""
    x = np.asarray([v for v in values if v is not None], float)
    n = len(x)
    if n == 0:
        return MeanCI(0, math.nan, math.nan)
    m = float(x.mean())
    if n < 2:
        return MeanCI(1, m, math.nan)
    sem = float(x.std(ddof=1)) / math.sqrt(n)
    return MeanCI(n, m, float(stats.t.ppf(0.5 + confidence / 2, n - 1)) * sem)


def mean_ci_along(samples: np.ndarray, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Column-wise mean and t half-width of (runs, time) samples (nan-aware)."""
    a = np.asarray(samples, float)
    n = np.sum(np.isfinite(a), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.nanmean(a, axis=0) if a.size else np.zeros(a.shape[1:])
        sd = np.nanstd(a, axis=0, ddof=1) if a.shape[0] > 1 else np.full(a.shape[1:], np.nan)
        tq = np.where(n > 1, stats.t.ppf(0.5 + confidence / 2, np.maximum(n - 1, 1)), np.nan)
        half = tq * sd / np.sqrt(n)
    return mean, half


@dataclass(frozen=True)
class PairedDiff:
    n: int               # pairs where both runs delivered
    mean: float          # mean of (variant - baseline)
    half_width: float
    p_value: float       # two-sided paired t test (nan for n < 2)


def paired_difference(baseline: Sequence[float], variant: Sequence[float],
                      confidence: float = 0.95) -> PairedDiff:
    """Paired t interval of ``variant - baseline`` (pairs with a None dropped)."""
    pairs = [(a, b) for a, b in zip(baseline, variant) if a is not None and b is not None]
    if not pairs:
        return PairedDiff(0, math.nan, math.nan, math.nan)
    a = np.array([p[0] for p in pairs], float)
    b = np.array([p[1] for p in pairs], float)
    ci = mean_ci(b - a, confidence)
    if ci.n < 2:
        p = math.nan
    elif np.all(b - a == (b - a)[0]):
        p = 1.0 if (b - a)[0] == 0 else 0.0
    else:
        p = float(stats.ttest_rel(b, a).pvalue)
    return PairedDiff(ci.n, ci.mean, ci.half_width, p)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success rate."""
    if n == 0:
        return (math.nan, math.nan)
    z = float(stats.norm.ppf(0.5 + confidence / 2))
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return (lo, hi)
