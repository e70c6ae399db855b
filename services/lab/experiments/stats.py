"""The statistics of `lfi report`, pure numpy: intervals over seeds, frames per
intervention, and the sub-goal distance as an early warning of takeovers.

- `mean_interval`: the mean over seeds and its 95 % Student-t interval,
  mean ± t_{0.975, n−1} · s / √n (s the sample standard deviation), with the t quantile
  from `T_975` for n − 1 ≤ 30 and its Cornish–Fisher expansion beyond.
- `paired_interval`: the paired t, the same interval over the differences of paired
  values (one version against another on the same seed, or on the same test episode).
- `roc_auc`: the probability that a positive step scores above a negative one (ties
  count half), from ranks (the Mann–Whitney U statistic).
- `warning_labels`, `lead_times`: which policy steps have a takeover starting within the
  next `horizon_s`, and how long before each takeover the score had been above an
  alarm threshold without a break.

Usage::

    iv = mean_interval([212.0, 180.5, 251.0])      # iv.mean, iv.low, iv.high, iv.n
    auc = roc_auc(scores, labels)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.driving import DRIVER_POLICY

T_975 = (
    12.7062,
    4.3027,
    3.1824,
    2.7764,
    2.5706,
    2.4469,
    2.3646,
    2.3060,
    2.2622,
    2.2281,
    2.2010,
    2.1788,
    2.1604,
    2.1448,
    2.1314,
    2.1199,
    2.1098,
    2.1009,
    2.0930,
    2.0860,
    2.0796,
    2.0739,
    2.0687,
    2.0639,
    2.0595,
    2.0555,
    2.0518,
    2.0484,
    2.0452,
    2.0423,
)
"""The 0.975 quantile of Student's t for 1..30 degrees of freedom."""
Z_975 = 1.959964


def t_quantile_975(df: int) -> float:
    """t_{0.975, df}: the table up to 30, then the Cornish–Fisher expansion (error < 1e-4)."""
    if df < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {df}")
    if df <= len(T_975):
        return T_975[df - 1]
    z = Z_975
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2) + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * df**3)


@dataclass(frozen=True)
class Interval:
    """The mean of n values and its 95 % Student-t interval (NaN where n < 2)."""

    n: int
    mean: float
    low: float
    high: float
    sd: float
    """Sample standard deviation (ddof 1)."""


def mean_interval(values: Sequence[float]) -> Interval:
    x = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=np.float64)
    n = int(x.size)
    if n == 0:
        return Interval(0, math.nan, math.nan, math.nan, math.nan)
    mean = float(x.mean())
    if n == 1:
        return Interval(1, mean, math.nan, math.nan, math.nan)
    sd = float(x.std(ddof=1))
    half = t_quantile_975(n - 1) * sd / math.sqrt(n)
    return Interval(n, mean, mean - half, mean + half, sd)


def paired_interval(a: Sequence[float | None], b: Sequence[float | None]) -> Interval:
    """The mean of the differences a_i − b_i and its 95 % Student-t interval (the paired t); a pair
    with a value missing (None or NaN) is left out."""
    if len(a) != len(b):
        raise ValueError(f"paired values must come in pairs: {len(a)} against {len(b)}")
    return mean_interval([x - y for x, y in zip(a, b) if _finite(x) and _finite(y)])  # type: ignore[operator]


def _finite(x: float | None) -> bool:
    return x is not None and math.isfinite(x)


def mean_variance(values: Sequence[float]) -> tuple[int, float, float]:
    """(n, mean, sample variance with ddof 1) of the finite values; NaN where undefined."""
    x = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=np.float64)
    if x.size == 0:
        return 0, math.nan, math.nan
    return int(x.size), float(x.mean()), float(x.var(ddof=1)) if x.size > 1 else math.nan


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of `x`, ties given the mean of the ranks they span."""
    order = np.argsort(x, kind="mergesort")
    sorted_x = x[order]
    _, first, counts = np.unique(sorted_x, return_index=True, return_counts=True)
    ranks_sorted = np.repeat(first + (counts + 1) / 2.0, counts)
    ranks = np.empty(x.size, dtype=np.float64)
    ranks[order] = ranks_sorted
    return ranks


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of `scores` for boolean `labels`; NaN without both classes."""
    scores, labels = np.asarray(scores, dtype=np.float64), np.asarray(labels, dtype=bool)
    if scores.shape != labels.shape:
        raise ValueError(f"scores {scores.shape} and labels {labels.shape} differ in shape")
    keep = ~np.isnan(scores)
    scores, labels = scores[keep], labels[keep]
    n_pos, n_neg = int(labels.sum()), int((~labels).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = average_ranks(scores)
    return float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def warning_labels(steps: dict[str, np.ndarray], horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(candidates, labels) over a drive's steps: the candidates are the policy's steps with a
    sub-goal distance; a label says a takeover starts in the same episode within (t, t + horizon_s]."""
    episode, time, starts = steps["episode"], steps["sim_time"], steps["takeover_start"]
    candidates = (steps["driver"] == DRIVER_POLICY) & ~np.isnan(steps["subgoal_distance"])
    labels = np.zeros(episode.size, dtype=bool)
    for j in np.flatnonzero(starts):
        before = (episode == episode[j]) & (time < time[j]) & (time >= time[j] - horizon_s - 1e-9)
        labels |= before
    return candidates, labels & candidates


@dataclass(frozen=True)
class LeadTimes:
    """How early the alarm (score above `threshold`) rose before the takeovers."""

    threshold: float
    leads: np.ndarray
    """Per takeover with a policy step before it, s (0 where the alarm was not up)."""

    @property
    def median(self) -> float:
        return float(np.median(self.leads)) if self.leads.size else math.nan

    @property
    def detected(self) -> float:
        """Fraction of takeovers with the alarm up at the step before."""
        return float(np.mean(self.leads > 0)) if self.leads.size else math.nan


def lead_times(steps: dict[str, np.ndarray], threshold: float) -> LeadTimes:
    """For each takeover, the time from the start of the unbroken run of above-`threshold`
    policy steps that ends at the step before it, to the takeover (0 if that step is below)."""
    episode, time, driver, score = steps["episode"], steps["sim_time"], steps["driver"], steps["subgoal_distance"]
    leads = []
    for j in np.flatnonzero(steps["takeover_start"]):
        i = j - 1
        if i < 0 or episode[i] != episode[j] or driver[i] != DRIVER_POLICY:
            continue  # no policy step right before it: nothing to warn from
        first = None
        while i >= 0 and episode[i] == episode[j] and driver[i] == DRIVER_POLICY and score[i] > threshold:
            first, i = i, i - 1
        leads.append(0.0 if first is None else float(time[j] - time[first]))
    return LeadTimes(threshold, np.asarray(leads, dtype=np.float64))


def alarm_threshold(scores: np.ndarray, labels: np.ndarray, false_alarm_rate: float = 0.05) -> float:
    """The score above which only `false_alarm_rate` of the negative steps lie."""
    negatives = np.asarray(scores, dtype=np.float64)[~np.asarray(labels, dtype=bool)]
    negatives = negatives[~np.isnan(negatives)]
    return float(np.quantile(negatives, 1.0 - false_alarm_rate)) if negatives.size else math.nan
