"""The expert policy π*: a lane-following controller that brakes for the car ahead.

It reads only the privileged `Features` of a step, so the same expert drives every
backend that reports them. Steering is highway-env's ControlledVehicle law (a
proportional lateral-speed command, then a proportional heading-rate command, turned
into a wheel angle through the bicycle model), with the lane's curvature ahead as
feed-forward; the speed it aims across the lane is capped (`max_lateral_speed`), so a
lane change is a gentle manoeuvre a car makes at highway speed. Braking is on/off on
time-to-collision and time headway, with hysteresis: once braking, it brakes until both
are well clear (`brake_release_ttc_s`, `brake_release_headway_s`), so the brake label is
a state a camera can see (a closing gap) rather than a flip every other step. The
expert holds no state of its own: whoever drives it keeps whether it was braking (the
overseer per vehicle, `CleanExpert` for itself) and passes it in.
"""

from __future__ import annotations

import math

import numpy as np

from common.driving import COMMAND_FOLLOW, COMMAND_RIGHT, Features, wrap_angle
from common.oversight import ExpertSettings


class Expert:
    """π*(s_t, c_t): `act(features) -> [steer, brake]`."""

    def __init__(self, settings: ExpertSettings | None = None):
        self.settings = settings or ExpertSettings()

    def act(self, f: Features, braking: bool = False) -> np.ndarray:
        """[steer, brake] at step `f`; `braking`: whether the expert was braking at the step before."""
        return np.array([self.steer(f), self.brake(f, braking)], dtype=np.float32)

    def steer(self, f: Features) -> float:
        return self.steer_at(f, f.lateral_offset, f.heading_error)

    def steer_at(self, f: Features, lateral_offset: float, heading_error: float) -> float:
        """`steer` with the car at ``lateral_offset`` and ``heading_error`` instead of `f`'s (a predicted
        state of the danger judgement, services/overseer/danger.py), the rest of `f` as it is."""
        s = self.settings
        lateral_offset = aimed_offset(f, lateral_offset, s.yield_clearance_m)
        speed = max(f.speed, 1.0)
        scale = min(1.0, s.gain_speed / speed) if s.gain_speed > 0 else 1.0
        lateral_speed_command = _clip(-s.kp_lateral * scale * lateral_offset, -s.max_lateral_speed, s.max_lateral_speed)
        heading_command = math.asin(_clip(lateral_speed_command / speed, -1.0, 1.0))
        heading_command = _clip(heading_command, -s.max_heading_command, s.max_heading_command)
        # In a steady turn the body points outside the direction of motion by the slip
        # angle; aim the body there, or the car settles off-centre in every curve.
        steady_slip = math.asin(_clip(f.wheelbase_half * f.curvature, -1.0, 1.0))
        heading_reference = f.curvature * speed * s.tau_pursuit + heading_command - steady_slip
        heading_rate_command = s.kp_heading * scale * wrap_angle(heading_reference - heading_error)
        # Feed-forward for following the curve itself: yaw rate = curvature × speed.
        heading_rate_command += f.curvature * speed
        slip = math.asin(_clip(f.wheelbase_half / speed * heading_rate_command, -1.0, 1.0))
        wheel_angle = math.atan(2 * math.tan(slip))
        return _clip(wheel_angle / f.max_steering, -1.0, 1.0)

    def brake(self, f: Features, braking: bool = False) -> float:
        """1.0 to brake at step `f`, else 0.0; `braking`: whether the expert was braking at the step before
        (then it goes on braking until the release thresholds are passed)."""
        s = self.settings
        if braking:
            clear = f.ttc > s.brake_release_ttc_s and f.gap > s.brake_gap_m + s.brake_release_headway_s * f.speed
            return 0.0 if clear else 1.0
        too_close = f.gap < s.brake_gap_m + s.brake_headway_s * f.speed
        return 1.0 if (f.ttc < s.brake_ttc_s or too_close) else 0.0


def aimed_offset(f: Features, lateral_offset: float, yield_clearance_m: float) -> float:
    """The offset the expert steers to remove, for the car at ``lateral_offset`` from the commanded lane's centre:
    that one, or, while it yields a lane change (`ExpertSettings.yield_clearance_m`), the offset from the centre of
    the lane it is leaving (lateral offsets grow rightwards, so that lane's centre is a lane width the other way).
    A lane change is under way where the corridor spans two lanes (the highway's; a truck's commands are routes)."""
    changing = f.command != COMMAND_FOLLOW and f.corridor_hi - f.corridor_lo > 1.5 * f.lane_width
    if not changing or yield_clearance_m <= 0 or abs(lateral_offset) <= f.lane_width / 2:
        return lateral_offset
    right = f.command == COMMAND_RIGHT
    if (f.clear_right if right else f.clear_left) >= yield_clearance_m:
        return lateral_offset
    return lateral_offset + (f.lane_width if right else -f.lane_width)


def _clip(x: float, lo: float, hi: float) -> float:
    """``float(np.clip(x, lo, hi))`` for one float, NaN kept, at a fraction of its cost (the danger
    judgement steers the expert some fifty times a step)."""
    return float(lo if x < lo else hi if x > hi else x)
