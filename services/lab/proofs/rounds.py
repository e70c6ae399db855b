"""Ratios measured in alternating rounds, and whether the rounds agree (pure; `lfi bench` prints them).

A shared machine's speed drifts by tens of per cent within minutes (another job starts,
a core is taken), so two sides measured one after the other compare the machine's moods.
`lfi bench` measures each side of a ratio in rounds, A, B, A, B, ..., and takes the
ratio B / A within each round, where both sides met nearly the same machine;
`ratio_stats` gives the median of those per-round ratios, their spread (min-max and
the interquartile range) and a verdict:

- ``unstable``: the per-round ratios disagree by more than ``tolerance`` of their median
  (max - min > tolerance x median): the machine changed within rounds, or the part itself
  is noisy at this length; no single number describes it;
- ``not separable``: the rounds agree, but their range holds 1 (min <= 1 <= max): A and B
  cannot be told apart at this spread (for a cost: no cost measurable);
- ``clear``: the rounds agree, all on one side of 1.

With one round there is no spread, and the verdict says so (``one round``)::

    >>> ratio_stats([50.0, 48.0, 52.0], [47.0, 45.6, 48.9]).text()
    '0.94 (0.94-0.95 over 3 rounds)'
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import dataclass

TOLERANCE = 0.15
"""How far per-round ratios may spread, as a fraction of their median, before a part is called unstable."""


@dataclass(frozen=True)
class RoundRatios:
    """The per-round ratios B / A of one part, and what they say together."""

    ratios: tuple[float, ...]
    median: float
    low: float
    high: float
    q1: float
    q3: float
    verdict: str
    """clear, not separable, unstable, or one round."""

    def text(self) -> str:
        """The median and its spread, led by the verdict unless it is clear."""
        spread = f"{self.low:.2f}-{self.high:.2f} over {len(self.ratios)} rounds"
        if self.verdict == "clear":
            return f"{self.median:.2f} ({spread})"
        if self.verdict == "one round":
            return f"{self.median:.2f} (one round: no spread)"
        return f"{self.verdict}: {self.median:.2f} ({spread})"

    def as_dict(self) -> dict:
        return {"ratios": list(self.ratios), "median": self.median, "low": self.low, "high": self.high, "q1": self.q1, "q3": self.q3, "verdict": self.verdict}


def ratio_stats(a: Sequence[float], b: Sequence[float], tolerance: float = TOLERANCE) -> RoundRatios:
    """B / A per round (``a[i]`` and ``b[i]`` measured in round i), their median, spread and verdict."""
    if len(a) != len(b) or not a:
        raise ValueError(f"one A and one B per round, and at least one round: got {len(a)} and {len(b)}")
    if any(x <= 0 for x in a):
        raise ValueError(f"every A must be positive to divide by, got {list(a)}")
    ratios = tuple(y / x for x, y in zip(a, b))
    median = statistics.median(ratios)
    low, high = min(ratios), max(ratios)
    q1, q3 = _quartiles(ratios)
    return RoundRatios(ratios, median, low, high, q1, q3, verdict(ratios, tolerance))


def verdict(ratios: Sequence[float], tolerance: float = TOLERANCE) -> str:
    """``unstable``, ``not separable``, ``clear`` or ``one round``, as the module docstring says."""
    if len(ratios) == 1:
        return "one round"
    low, high, median = min(ratios), max(ratios), statistics.median(ratios)
    if high - low > tolerance * abs(median):
        return "unstable"
    if low <= 1.0 <= high:
        return "not separable"
    return "clear"


def _quartiles(values: Sequence[float]) -> tuple[float, float]:
    if len(values) < 2:
        return values[0], values[0]
    q1, _, q3 = statistics.quantiles(values, n=4, method="inclusive")
    return q1, q3
