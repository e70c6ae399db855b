"""The delayed overseer: when to take over, and for how long.

`Overseer.judge(vehicle_id, episode, features)` is called once per step of each
vehicle it watches and returns that step's `Verdict`. It implements the paper's
effective policy π_eff: the expert drives at step t when the danger judgement p_c
fired at step t − k*, where k* is the reaction delay; the takeover lasts until the
vehicle has been judged safe for a hold time. The decision is a deterministic
function of the features seen and the seed: each vehicle has its own state and each
of its episodes its own random stream (seeded from the overseer seed, the vehicle id
and the episode id), so one overseer watching many vehicles decides for each exactly
as it would alone, and a restarted overseer decides a new episode as the old would have.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from common.driving import Features, Verdict
from common.oversight import OverseerSettings
from services.overseer.danger import judge_danger
from services.overseer.expert import Expert


@dataclass
class _Watch:
    """What the overseer remembers about one vehicle."""

    rng: np.random.Generator | None = None
    episode: int = -1
    last_step: int = -1
    takeover: bool = False
    start_at: int | None = None
    safe_steps: int = 0
    danger_streak: int = 0
    braking: bool = False
    """Whether the expert would have braked at the last step (its brake's hysteresis), followed whoever drove."""
    opinion: np.ndarray | None = None
    """The expert's action at the last step judged, whoever drove it (the dagger mode's label)."""
    streak_cause: str | None = None
    """The danger reason of the first step of the current danger streak."""
    pending_cause: str | None = None
    """The reason of the streak that scheduled the takeover still to come (`start_at`)."""
    cause: str | None = None
    """The reason of the latest takeover."""


class Overseer:
    """The simulated overseer; see the module docstring."""

    def __init__(self, settings: OverseerSettings | None = None):
        self.settings = settings or OverseerSettings()
        self.expert = Expert(self.settings.expert)
        self._watches: dict[str, _Watch] = {}

    @property
    def dt(self) -> float:
        return 1.0 / self.settings.policy_hz

    def describe(self) -> str:
        s = self.settings
        return f"the simulated overseer (delay {s.delay.seconds:.2f} s, horizon {s.danger.horizon_s:.2f} s)"

    def watches(self, vehicle_id: str) -> bool:
        """Every vehicle: one simulated overseer judges a whole fleet, each vehicle on its own."""
        return True

    def judge(self, vehicle_id: str, episode: int, f: Features, demonstrate: bool = False) -> Verdict:
        """The verdict for step `f.step`; with `demonstrate` the expert drives it whatever the danger
        (iteration 0's demonstrations), while the takeover logic runs on as usual."""
        w = self._watch(vehicle_id)
        if episode != w.episode or w.rng is None:
            w.episode, w.last_step, w.takeover, w.start_at, w.safe_steps, w.danger_streak, w.braking = episode, -1, False, None, 0, 0, False
            w.streak_cause = w.pending_cause = w.cause = None
            w.rng = np.random.default_rng([self.settings.seed, zlib.crc32(vehicle_id.encode()), episode])
        if f.step <= w.last_step:
            raise ValueError(f"{vehicle_id}: step {f.step} of episode {episode} judged after step {w.last_step}")
        w.last_step = f.step
        why = self._judge(f)
        danger = why is not None
        if danger and w.danger_streak == 0:
            w.streak_cause = why
        w.danger_streak = w.danger_streak + 1 if danger else 0
        # Safe enough to hand back: no danger, and no vehicle right alongside.
        safe = not danger and min(f.clear_left, f.clear_right) >= self.settings.handback_clearance_m
        if w.takeover:
            w.safe_steps = w.safe_steps + 1 if safe else 0
            if w.safe_steps >= self._hold_steps:
                w.takeover = False
        else:
            confirm = max(1, self.settings.danger.confirm_steps)
            if w.danger_streak >= confirm and w.start_at is None:
                first = f.step - confirm + 1
                w.start_at = max(first + self.settings.delay.sample_steps(w.rng, self.dt), f.step)
                w.pending_cause = w.streak_cause
            if w.start_at is not None and f.step >= w.start_at:
                # The step the takeover starts on counts towards the hold if it is safe.
                w.takeover, w.start_at, w.safe_steps, w.cause = True, None, int(safe), w.pending_cause
        takeover = w.takeover or demonstrate
        w.opinion = self.expert.act(f, braking=w.braking)
        w.braking = bool(w.opinion[1] >= 0.5)
        action = w.opinion if takeover else None
        return Verdict(episode=episode, step=f.step, takeover=takeover, danger=danger, action=action)

    def opinion(self, vehicle_id: str) -> np.ndarray | None:
        """The expert's action at the last step judged of `vehicle_id`, whoever drove it (None before any)."""
        w = self._watches.get(vehicle_id)
        return None if w is None or w.opinion is None else w.opinion.copy()

    def takeover_cause(self, vehicle_id: str) -> str | None:
        """Why the vehicle's latest takeover came: the danger reason of p_c (services/overseer/danger.py:
        "departure", the steering's fault, or "collision", a gap the brake must keep or a vehicle
        alongside) at the first step of the danger streak that scheduled it; None before any."""
        w = self._watches.get(vehicle_id)
        return None if w is None else w.cause

    def forget(self, vehicle_id: str) -> None:
        """Drop a vehicle that has gone (its state would otherwise linger)."""
        self._watches.pop(vehicle_id, None)

    def _judge(self, f: Features) -> str | None:
        danger = self.settings.danger
        return judge_danger(f, danger, self.dt, danger.reaction_steps(self.settings.delay, self.dt), self.expert)

    def idle(self) -> None:
        """Nothing to read between states."""

    @property
    def _hold_steps(self) -> int:
        return max(1, int(round(self.settings.hold_s / self.dt)))

    def _watch(self, vehicle_id: str) -> _Watch:
        return self._watches.setdefault(vehicle_id, _Watch())
