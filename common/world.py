"""The settings of the highway-env world (`highway`, `racetrack`), apart from the
simulator that implements them (services/actor/highway.py), so that what is not an
actor can name a world without loading highway-env: the learner records the world of
its run in ``config.toml``, the command lines and the one-process experiment build
one::

    WorldSettings(scenario="racetrack").resolved()   # the scenario's defaults filled in
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass


class Scenario(enum.StrEnum):
    """A highway-env world."""

    highway = "highway"
    """A multi-lane road with traffic; commands follow, left and right."""
    racetrack = "racetrack"
    """A curvy track, follow only."""


SCENARIOS = tuple(s.value for s in Scenario)

MIN_SIMULATION_HZ = 15.0
"""The physics runs at least this fast, Hz (highway-env's own default is 15)."""

SCENARIO_DEFAULTS = {
    # px per metre, target speed m/s, max steering rad, traffic vehicles
    "highway": (4.0, 25.0, 0.25, 20),
    "racetrack": (3.5, 10.0, math.pi / 4, 0),
}

VIEW_DEFAULTS = {
    # px per metre along the road, px per metre the scene is drawn at before it is averaged down, the ego's place from the frame's rear edge
    "highway": (1.6, 8.0, 0.25),
    "racetrack": (None, None, 0.5),
}
"""The camera of each scenario beside `scaling` (across the road). The highway's frame is
anisotropic: 4 px/m across (a lane is 16 px, so the expert's 0.1–0.5 m offsets are
visible) and 1.6 px/m along (39 m ahead of the ego, the brake rule's range at 25 m/s,
13 m behind), drawn at 8 px/m and block-averaged, so edges land between pixels as grey
levels (anti-aliased). The paper's view, and this project's before it: 1.75 px/m both
ways, aliased, the ego at 0.3 (`scaling=1.75, scaling_along=1.75, render_scaling=1.75,
ego_at=0.3`). The racetrack's curves need the same scale both ways (None: `scaling`)."""


@dataclass
class WorldSettings:
    """Settings of the driving world (highway-env backend)."""

    scenario: Scenario = Scenario.highway
    """`highway` (multi-lane road with traffic, lane-change commands) or `racetrack` (curvy track, follow only)."""
    seed: int = 0
    """Seed of the first episode; episode i uses seed + i unless reset() is given one."""
    policy_hz: float = 5.0
    """Agent steps per simulated second (the paper drove at 4 frames/s, so its k = 5 is 1.25 s)."""
    simulation_hz: float | None = None
    """Physics steps per simulated second, a whole multiple of policy_hz (default: the
    smallest at or above 15 Hz, so 15 at 5 Hz and 16 at the paper's 4 Hz)."""
    frame_size: int = 84
    """Side of the square grayscale frame, pixels."""
    frame_stack: int = 4
    """Frames per observation (the newest last)."""
    scaling: float | None = None
    """Camera zoom across the road, pixels per metre (default per scenario: highway 4, racetrack 3.5; the paper's view: 1.75)."""
    scaling_along: float | None = None
    """Camera zoom along the road, pixels per metre (default: highway 1.6, racetrack = scaling; the paper's view: 1.75)."""
    render_scaling: float | None = None
    """The scene is drawn at this many pixels per metre, then block-averaged down to the frame (anti-aliasing):
    a whole multiple of both zooms (default: highway 8, racetrack = scaling; equal to the zooms: no averaging)."""
    ego_at: float | None = None
    """Where the ego sits along the frame, as a fraction from its rear edge (default: highway 0.25, racetrack 0.5; the paper's view 0.3)."""
    traffic: int | None = None
    """Other vehicles (default per scenario: highway 20, racetrack 0)."""
    lanes: int = 4
    """Lanes of the highway scenario."""
    target_speed: float | None = None
    """Speed the PID holds unless braking, m/s (default: highway 25, racetrack 10)."""
    max_steering: float | None = None
    """Steering angle at steer = ±1, radians (default: highway 0.25, racetrack π/4)."""
    speed_gain: float = 1.0
    """Proportional gain of the speed controller, (m/s²) per (m/s)."""
    brake_decel: float = 5.0
    """Deceleration while braking, m/s² (the car stops; it never reverses)."""
    episode_seconds: float = 120.0
    """Episodes are truncated after this much simulated time."""
    lane_change_every_s: tuple[float, float] = (6.0, 16.0)
    """Highway: the planner issues a lane change after a uniform random wait in this range, seconds."""
    lane_change_timeout_s: float = 8.0
    """Highway: a lane change not completed in this time is abandoned (command back to follow)."""
    min_lane_change_gap_m: float = 15.0
    """Highway: the planner only commands a lane change when the target lane is this clear ahead and behind."""

    def resolved(self) -> WorldSettings:
        """A copy with the per-scenario defaults filled in."""
        if self.scenario not in SCENARIO_DEFAULTS:
            raise ValueError(f"unknown scenario {self.scenario!r}; choose one of {SCENARIOS}")
        if not self.policy_hz > 0:
            raise ValueError(f"policy_hz must be > 0, got {self.policy_hz!r}")
        simulation_hz = self.simulation_hz if self.simulation_hz is not None else self.policy_hz * math.ceil(MIN_SIMULATION_HZ / self.policy_hz - 1e-9)
        ratio = simulation_hz / self.policy_hz
        if abs(ratio - round(ratio)) > 1e-9 or ratio < 1:
            raise ValueError("simulation_hz must be a whole multiple of policy_hz")
        scaling, speed, steer, traffic = SCENARIO_DEFAULTS[self.scenario]
        along, render, ego_at = VIEW_DEFAULTS[self.scenario]
        scaling = scaling if self.scaling is None else self.scaling
        along = (along or scaling) if self.scaling_along is None else self.scaling_along
        render = (render or max(scaling, along)) if self.render_scaling is None else self.render_scaling
        ego_at = ego_at if self.ego_at is None else self.ego_at
        if not (scaling > 0 and along > 0):
            raise ValueError(f"the camera's zooms must be positive, got {scaling} and {along} px/m")
        for name, zoom in (("scaling", scaling), ("scaling_along", along)):
            if abs(render / zoom - round(render / zoom)) > 1e-6 or round(render / zoom) < 1:
                raise ValueError(f"render_scaling {render} px/m must be a whole multiple of {name} {zoom} px/m")
        if not 0.0 <= ego_at <= 1.0:
            raise ValueError(f"ego_at must be a fraction in [0, 1], got {ego_at}")
        return dataclasses.replace(
            self,
            simulation_hz=float(simulation_hz),
            scaling=scaling,
            scaling_along=along,
            render_scaling=render,
            ego_at=ego_at,
            target_speed=speed if self.target_speed is None else self.target_speed,
            max_steering=steer if self.max_steering is None else self.max_steering,
            traffic=traffic if self.traffic is None else self.traffic,
        )

    @property
    def dt(self) -> float:
        return 1.0 / self.policy_hz

    @property
    def supersampling(self) -> tuple[int, int]:
        """Rendered pixels averaged into one frame pixel, (along, across) the road (of resolved settings)."""
        assert self.render_scaling is not None and self.scaling is not None and self.scaling_along is not None, "resolved() sets them"
        return round(self.render_scaling / self.scaling_along), round(self.render_scaling / self.scaling)
