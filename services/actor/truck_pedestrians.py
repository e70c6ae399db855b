"""The pedestrians of the simulated truck's scenarios: where they appear and how they walk.

A `Walker` is one person in path coordinates (services/actor/truck_path.py); a
`Crowd` moves one episode's walkers as its command says: ``pedestrian`` (one person
ahead, slower than the truck, sometimes pausing), ``confront`` (people coming towards
the truck in the left half) and ``cross`` (one person waiting beside the path who
crosses in front of the truck); ``path`` has nobody. `TruckSimEnv`
(services/actor/truck_sim.py) places their bodies and judges gaps and contact::

    crowd = Crowd(TRUCK_CROSS, settings, rng, [Walker(body)], front_m=0.245, rear_m=0.215)
    crowd.start(truck_s)
    every control step: crowd.plan(sim_time, truck_s)
    every physics step: crowd.move(dt)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.driving import TRUCK_CONFRONT, TRUCK_CROSS, TRUCK_PEDESTRIAN
from services.actor.truck_sim_settings import TruckSimSettings

PEDESTRIAN_RADIUS_M = 0.2
"""A pedestrian's footprint (a circle) for gaps and contact."""
WALK_ACCEL = 1.0
"""How fast a pedestrian changes its walking speed, m/s²."""
FOLLOW_WAIT_M = 15.0
"""pedestrian: the person ahead stops and waits once this far ahead of the truck, m."""


@dataclass
class Walker:
    """One pedestrian, in path coordinates (s along, d to the right, both unwrapped)."""

    body: int
    active: bool = False
    s: float = 0.0
    d: float = 0.0
    v_s: float = 0.0
    """Speed along the path, m/s (negative: towards the truck)."""
    v_d: float = 0.0
    """Speed across the path, m/s (positive: to the right)."""
    cruise: float = 0.0
    """Walking speed when not pausing, m/s."""
    wanted_v_s: float | None = None
    """pedestrian: the speed along the path it is changing to (people slow down and
    speed up over a second or so; nobody stops dead), m/s."""
    toggle_at: float = 0.0
    """pedestrian: when it next stops or walks on, s of sim time."""
    target_d: float = 0.0
    """cross: the offset where its crossing ends."""
    trigger_s: float = 0.0
    """cross: it steps out once the truck's bumper passes this arc length."""
    radius: float = PEDESTRIAN_RADIUS_M


class Crowd:
    """The pedestrians of one episode's scenario: where they appear and how they walk.

    `plan` runs once per control step (decisions: pausing, stepping out, reappearing
    ahead); `move` runs every physics step (walking)."""

    def __init__(self, command: int, settings: TruckSimSettings, rng: np.random.Generator, walkers: list[Walker], front_m: float, rear_m: float):
        self.command, self.settings, self.rng = command, settings, rng
        self.walkers = walkers
        self.front_m, self.rear_m = front_m, rear_m
        """The truck's front and rear bumpers, m ahead of and behind its reference point."""

    @property
    def active(self) -> list[Walker]:
        return [w for w in self.walkers if w.active]

    def start(self, truck_s: float) -> None:
        s = self.settings
        if self.command == TRUCK_PEDESTRIAN:
            w = self.walkers[0]
            gap = self._uniform(s.follow_start_gap)
            w.active, w.s, w.d = True, truck_s + self.front_m + w.radius + gap, float(self.rng.uniform(-0.1, 0.1))
            w.cruise = w.v_s = w.wanted_v_s = self._uniform(s.walk_speed)
            w.toggle_at = self._uniform(s.follow_pause_every_s)
        elif self.command == TRUCK_CONFRONT:
            # The first appears soon, so short episodes meet someone too.
            ahead = truck_s + self._uniform((6.0, 10.0))
            for w in self.walkers:
                self._come_towards(w, ahead)
                ahead += self._uniform(s.confront_spacing_m)
        elif self.command == TRUCK_CROSS:
            self._wait_to_cross(self.walkers[0], truck_s + self._uniform(s.cross_spacing_m))

    def plan(self, t: float, truck_s: float) -> None:
        if self.command == TRUCK_PEDESTRIAN:
            self._pause_or_walk(self.walkers[0], t, truck_s)
        elif self.command == TRUCK_CONFRONT:
            for w in self.walkers:
                if w.s < truck_s - 3.0:  # passed: someone new comes along further ahead
                    furthest = max(o.s for o in self.walkers)
                    self._come_towards(w, max(truck_s + self._uniform(self.settings.confront_spacing_m), furthest + 6.0))
        elif self.command == TRUCK_CROSS:
            self._cross(self.walkers[0], truck_s)

    def move(self, dt: float) -> None:
        for w in self.active:
            if w.wanted_v_s is not None:
                change = WALK_ACCEL * dt
                w.v_s = min(w.wanted_v_s, w.v_s + change) if w.v_s < w.wanted_v_s else max(w.wanted_v_s, w.v_s - change)
            w.s += w.v_s * dt
            if w.v_d != 0.0:
                w.d += w.v_d * dt
                if (w.target_d - w.d) * w.v_d <= 0:  # reached the far side
                    w.d, w.v_d = w.target_d, 0.0

    def _uniform(self, bounds: tuple[float, float]) -> float:
        return float(self.rng.uniform(*bounds))

    def _pause_or_walk(self, w: Walker, t: float, truck_s: float) -> None:
        # A truck left far behind (stopped, say) finds the person waiting for it.
        if w.s - truck_s > FOLLOW_WAIT_M:
            w.wanted_v_s, w.toggle_at = 0.0, t
            return
        if t < w.toggle_at:
            return
        if w.wanted_v_s is not None and w.wanted_v_s > 0:
            w.wanted_v_s, w.toggle_at = 0.0, t + self._uniform(self.settings.follow_pause_s)
        else:
            w.wanted_v_s, w.toggle_at = w.cruise, t + self._uniform(self.settings.follow_pause_every_s)

    def _come_towards(self, w: Walker, s: float) -> None:
        w.active, w.s, w.d = True, s, self._uniform(self.settings.confront_lateral)
        w.v_s, w.v_d = -self._uniform(self.settings.walk_speed), 0.0

    def _wait_to_cross(self, w: Walker, s: float) -> None:
        st = self.settings
        side = 1.0 if self.rng.random() < 0.5 else -1.0
        edge = st.path_width / 2
        w.active, w.s, w.v_s, w.v_d = True, s, 0.0, 0.0
        w.d = side * (edge + self._uniform(st.cross_waiting_offset))
        w.target_d = -side * (edge + self._uniform(st.cross_waiting_offset))
        w.cruise = self._uniform(st.walk_speed)
        w.trigger_s = s - self._uniform(st.cross_trigger_m)

    def _cross(self, w: Walker, truck_s: float) -> None:
        bumper = truck_s + self.front_m
        if w.v_d == 0.0 and w.d != w.target_d and bumper >= w.trigger_s:
            w.v_d = math.copysign(w.cruise, w.target_d - w.d)
        elif truck_s - self.rear_m > w.s + 1.0:  # the truck is past: the next crossing lies ahead
            self._wait_to_cross(w, truck_s + self._uniform(self.settings.cross_spacing_m))
