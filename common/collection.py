"""How actors turn driving into training data, as every part sees it: the collection
modes (``demo``, ``col``, ``lbb``), the settings of backtracking, and the steering noise
of the demonstrations.

The actor's `services.actor.backtracker.Backtracker` cuts segments by these settings
and `services.actor.noise.SteeringNoise` draws the noise; the learner schedules them
(the schedule message carries the mode, M, M' and k), the codec accepts only these
modes, and the one-process experiment and the run's ``config.toml`` hold them::

    BacktrackSettings(mode="lbb", m=5, k=5)     # ValueError for an unknown mode
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Literal, get_args

Mode = Literal["demo", "col", "lbb", "dagger", "lfd"]
"""demo: every step (the expert demonstrating); col (Cycle-of-Learning): the expert's
steps; lbb (Learning by Backtracking): the expert's steps plus the backtracked ones;
and two references the paper does not run: dagger (every step, labelled with the
expert's action at the state the policy reached: the ceiling of learning from the
policy's own states) and lfd (the expert demonstrates every iteration: learning from
demonstrations alone, the reference for data efficiency)."""
MODES: tuple[str, ...] = get_args(Mode)
PAPER_MODES: tuple[str, ...] = ("demo", "col", "lbb")
"""The paper's three modes; `lfi rollout` counts what each would keep."""
IN_PROCESS_MODES: tuple[str, ...] = ("dagger", "lfd")
"""Reference modes only the one-process experiment runs (`lfi experiment`, `lfi sweep`): dagger asks the
overseer's expert for its action at every step, which only a simulated overseer in the same process gives."""


class CollectionMode(enum.StrEnum):
    """The collection modes as a command line's choice (`Mode`'s values)."""

    demo = "demo"
    col = "col"
    lbb = "lbb"
    dagger = "dagger"
    lfd = "lfd"


assert tuple(CollectionMode) == MODES, "CollectionMode and Mode must name the same modes"


@dataclass
class BacktrackSettings:
    """How the actor turns its steps into training segments."""

    mode: str = "lbb"
    """Collection mode: demo, col, lbb, dagger or lfd."""
    m: int = 5
    """M: policy steps before a takeover that are relabelled (lbb)."""
    m_post: int | None = None
    """M': policy steps after a takeover that are kept (lbb); default M."""
    k: int = 5
    """Steps of unlabelled look-ahead after the last labelled step (the sub-goal's o_{t+k})."""
    demo_segment_steps: int = 100
    """Labelled steps per segment in demo mode."""

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"unknown collection mode {self.mode!r}; choose one of {MODES}")
        if self.m < 0 or self.k < 0 or (self.m_post is not None and self.m_post < 0):
            raise ValueError("m, m_post and k must be >= 0")
        if self.demo_segment_steps < 1:
            raise ValueError("demo_segment_steps must be >= 1")

    @property
    def post(self) -> int:
        return self.m if self.m_post is None else self.m_post


@dataclass
class NoiseSettings:
    """Steering noise of the demonstrations."""

    std: float = 0.02
    """Gaussian steering jitter every step (steer units; this project's before: 0.05)."""
    kick_probability: float = 0.04
    """Chance per step that a held kick starts."""
    kick_size: float = 0.15
    """Largest kick, steer units (uniform in ±kick_size). At 25 m/s a kick of 0.15 held for a second moves
    the car ~1 m across its lane, the drift a cloned policy shows; this project's before: 0.4, sized for an
    expert that corrected at full lock, which its gentler successor cannot catch before the road's edge."""
    kick_steps: tuple[int, int] = (3, 6)
    """A kick lasts this many steps (inclusive range; before: 2 to 5)."""
