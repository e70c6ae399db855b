"""The vocabulary every part shares: commands, drivers, the action and the
privileged per-step features the overseer and the metrics read.

An action is a float32 array ``[steer, brake]`` with steer in [-1, 1] (-1 full left,
+1 full right, as in the paper) and brake in {0, 1}. `validate_action` is the one
place that decides what a legal action is; backends call it before touching a
simulator or a motor, so an illegal action is an error, never a silent clip.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from common.backends import COMMAND_NAMES, TRUCK_COMMAND_NAMES  # noqa: F401 (part of the shared vocabulary)

# The commands' names are declared with their backends (common/backends.py, which a
# command line reads without numpy); their indices here.
COMMAND_FOLLOW, COMMAND_LEFT, COMMAND_RIGHT = 0, 1, 2
TRUCK_PATH, TRUCK_PEDESTRIAN, TRUCK_CONFRONT, TRUCK_CROSS = 0, 1, 2, 3
MAX_COMMANDS = 4
"""Commands the messages accept (the largest backend's)."""

DRIVER_POLICY, DRIVER_EXPERT = 0, 1
DRIVER_NAMES = ("policy", "expert")

STEER, BRAKE = 0, 1
ACTION_SIZE = 2

# Features stay finite so they travel as plain floats: beyond these caps what is ahead
# is "far away" and "never reached", and nothing is alongside. Every backend uses them.
GAP_MAX_M = 200.0
TTC_MAX_S = 100.0
SIDE_MAX_M = 10.0
PEDESTRIAN_GAP_MAX_M = 50.0
"""The gap cap of the simulated truck among pedestrians: the 1/10 scale's tens of metres."""


class ActionError(ValueError):
    """An action that no backend may execute."""


MIN_SPEED_MPS = 0.5
"""Below this speed a wheel angle is not sized on lateral acceleration (nor read back from the yaw rate)."""


def wheel_angle_per_step(jerk_mps3: float, speed: float, wheelbase_half: float, dt: float) -> float:
    """How far the wheel angle may move in one step of `dt` s, rad, when the lateral
    acceleration it steers for, v²·δ/(2l) on the kinematic bicycle, may change at
    `jerk_mps3`: the one rate that the overseer's danger judgement assumes of the
    policy's steering and that the actor holds the policy to."""
    per_mps2 = 2 * wheelbase_half / max(speed, MIN_SPEED_MPS) ** 2  # wheel angle per m/s² of lateral acceleration
    return jerk_mps3 * per_mps2 * dt


def validate_action(action) -> np.ndarray:
    """Return ``action`` as float32 ``[steer, brake]``, or raise `ActionError`."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (ACTION_SIZE,):
        raise ActionError(f"action must have shape (2,) = [steer, brake], got {a.shape}")
    values = a.tolist()  # two Python floats: checked without a numpy call each (it runs several times a step)
    if not (math.isfinite(values[STEER]) and math.isfinite(values[BRAKE])):
        raise ActionError(f"action has non-finite values: {values}")
    if not -1.0 <= values[STEER] <= 1.0:
        raise ActionError(f"steer {values[STEER]} outside [-1, 1]")
    if values[BRAKE] not in (0.0, 1.0):
        raise ActionError(f"brake {values[BRAKE]} is not 0 or 1")
    return a.astype(np.float32)


@dataclass(frozen=True)
class Features:
    """What the world knows about the ego car at one step; never shown to the policy.

    Lateral coordinates are metres from the commanded lane's centre, growing to the
    right; angles are radians, positive clockwise in highway-env's frame (y down).
    """

    step: int
    """Steps since the episode began."""
    sim_time: float
    """Simulated seconds since the episode began."""
    distance: float
    """Metres driven since the episode began."""
    speed: float
    """m/s."""
    command: int
    """c_t: follow, left or right (a lane change on the highway)."""
    lateral_offset: float
    """Offset of the car's centre from the commanded lane's centre, m."""
    heading_error: float
    """Car heading minus lane heading, rad."""
    lane_width: float
    """Width of the commanded lane, m."""
    corridor_lo: float
    """Leftmost lateral offset the car may use (the commanded lane, plus the lane being left during a change), m."""
    corridor_hi: float
    """Rightmost lateral offset the car may use, m."""
    curvature: float
    """Mean curvature of the commanded lane just ahead, rad/m."""
    gap: float
    """Bumper-to-bumper gap to the vehicle ahead, m (capped)."""
    ttc: float
    """Time to collision with the vehicle ahead at current speeds, s (capped)."""
    clear_left: float
    """Side gap to the nearest vehicle alongside on the left, m (capped)."""
    clear_right: float
    """Side gap to the nearest vehicle alongside on the right, m (capped)."""
    on_road: bool
    crashed: bool
    x: float
    """World position, m."""
    y: float
    heading: float
    """World heading, rad."""
    yaw_rate: float
    """Heading change over the last step, rad/s."""
    target_speed: float
    """Speed the car's PID holds, m/s."""
    max_steering: float
    """Wheel angle at steer = ±1, rad."""
    wheelbase_half: float
    """Half the car's length, m (the bicycle model's lever arm)."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Features:
        names = {f.name for f in dataclasses.fields(cls)}
        missing = names - d.keys()
        if missing:
            raise ValueError(f"features missing fields: {sorted(missing)}")
        values = {n: d[n] for n in names}
        for n, v in values.items():
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"feature {n} is not finite: {v}")
        return cls(**values)


@dataclass(frozen=True)
class Verdict:
    """The overseer's word on step `step` of one vehicle's episode.

    When `takeover` is on, the vehicle must execute `action` (the expert's a*_t)
    instead of its policy's; `danger` says whether the overseer judged the step
    dangerous (the takeover follows a danger judgement after the reaction delay).
    """

    episode: int
    step: int
    takeover: bool
    danger: bool
    action: np.ndarray | None = None

    def __post_init__(self):
        if self.takeover and self.action is None:
            raise ValueError("a takeover verdict must carry the expert's action")


def wrap_angle(angle: float) -> float:
    """Angle in [-π, π)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi
