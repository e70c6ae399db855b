"""How each failure past the overseer came about, from a drive's steps file
(`services/lab/experiments/recording.py`): the first thing to read when the paper's premise, safe
learning, does not hold.

`failure_contexts(steps)` returns one `FailureContext` per step whose episode ended in a
crash or departure: who drove that last step, whether the overseer had flagged danger
in the seconds before it (and so was still waiting out its reaction delay), how long
ago it had handed control back, and where the car was in its corridor. Files written
before the diagnostic columns were added give what the basic columns allow (the danger
flag and the corridor are then unknown)::

    for c in failure_contexts(load_steps("runs/main/cell/steps/iter-2.npz")):
        print(c.describe())
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.driving import DRIVER_EXPERT


@dataclass(frozen=True)
class FailureContext:
    """The last step of an episode that ended in a failure past the overseer."""

    episode: int
    sim_time: float
    expert_drove: bool
    """The expert had control at the last step: the takeover came too late to save the car."""
    since_danger_s: float | None
    """From the first step of the last unbroken run of danger flags to the failure, s (NaN: no flag in the
    episode; None: unknown, a file without the danger column)."""
    since_handback_s: float
    """From the last step the expert drove to the failure, s (NaN: it never drove in this episode)."""
    corridor_margin_m: float
    """How far inside its corridor the car's centre was at the last step, m (negative: already outside; NaN: unknown)."""

    def describe(self) -> str:
        who = "the expert (too late)" if self.expert_drove else "the policy"
        if self.since_danger_s is None:
            danger = "danger flags not recorded"
        elif math.isnan(self.since_danger_s):
            danger = "no danger flagged"
        else:
            danger = f"danger flagged {self.since_danger_s:.1f} s before"
        handback = "" if math.isnan(self.since_handback_s) else f", {self.since_handback_s:.1f} s after a handback"
        margin = "" if math.isnan(self.corridor_margin_m) else f", {self.corridor_margin_m:+.2f} m inside the corridor"
        return f"episode {self.episode} at {self.sim_time:.1f} s: {who} drove; {danger}{handback}{margin}"


def failure_contexts(steps: dict[str, np.ndarray]) -> list[FailureContext]:
    """One context per failure in a drive's steps (see the module docstring)."""
    out = []
    for last in np.flatnonzero(steps["failure"]):
        episode = steps["episode"] == steps["episode"][last]
        first = int(np.flatnonzero(episode)[0])
        out.append(
            FailureContext(
                episode=int(steps["episode"][last]),
                sim_time=float(steps["sim_time"][last]),
                expert_drove=bool(steps["driver"][last] == DRIVER_EXPERT),
                since_danger_s=_since_danger(steps, first, int(last)),
                since_handback_s=_since_handback(steps, first, int(last)),
                corridor_margin_m=_corridor_margin(steps, int(last)),
            )
        )
    return out


def _since_danger(steps: dict[str, np.ndarray], first: int, last: int) -> float | None:
    if "danger" not in steps:
        return None
    flags = steps["danger"][first : last + 1]
    if not flags.any():
        return math.nan
    # the start of the run of flags that reaches the last flagged step
    end = first + int(np.flatnonzero(flags)[-1])
    start = end
    while start > first and steps["danger"][start - 1]:
        start -= 1
    return float(steps["sim_time"][last] - steps["sim_time"][start])


def _since_handback(steps: dict[str, np.ndarray], first: int, last: int) -> float:
    expert = np.flatnonzero(steps["driver"][first : last + 1] == DRIVER_EXPERT)
    if expert.size == 0:
        return math.nan
    return float(steps["sim_time"][last] - steps["sim_time"][first + int(expert[-1])])


def _corridor_margin(steps: dict[str, np.ndarray], last: int) -> float:
    if "corridor_lo" not in steps:
        return math.nan
    offset = steps["lateral_offset"][last]
    return float(min(offset - steps["corridor_lo"][last], steps["corridor_hi"][last] - offset))
