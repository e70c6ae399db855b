"""The danger judgement p_c: could the expert still save the car if it took over only
after the reaction delay?

`judge_danger(features, settings, dt, reaction_steps, expert)` answers for one step,
from that step's privileged features alone (a deterministic pure function, so the
overseer stays seeded and repeatable). It plays the paper's delayed intervention
forward: the policy keeps driving for the `reaction_steps` that pass between the
first dangerous step and the takeover, plus the one step until danger could next be
called, then the expert takes over and recovers with its own control law. The policy
is tried steering as it steers now, and (`DangerSettings.policy_jerk_mps3`,
`policy_bend_error`) drifting either way or missing what a bend needs, for an
excursion of at most `policy_change_s`. The step is dangerous when any of those
recoveries would leave the corridor or come too close to a vehicle alongside, or when
braking that starts only after the delay would not stop short of the car ahead.

The vehicle model is the kinematic bicycle that highway-env and the truck simulator
both integrate: the wheel angle δ turns the velocity by the slip angle
β = atan(½ tan δ) from the body's heading and yaws the body at v sin β / l. A policy
that over-steers in a bend can hold a zero heading error while it slides across the
lane at v sin β, so the slip is part of the prediction, and the current wheel angle is
read back from the measured yaw rate.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from common.driving import MIN_SPEED_MPS, Features, wheel_angle_per_step
from services.overseer.expert import Expert

if TYPE_CHECKING:
    from common.oversight import DangerSettings

PREDICTION_STEP_S = 0.05
"""Integration step of the prediction, s (at most; a policy step is split evenly)."""


def judge_danger(f: Features, s: DangerSettings, dt: float, reaction_steps: int = 0, expert: Expert | None = None) -> str | None:
    """p_c: why step `f` is dangerous ("departure", "collision"), or None if it is safe.

    `reaction_steps` is how many more steps the policy drives after this one is judged
    dangerous (the reaction delay, in steps); `expert` is the controller that then
    recovers (the default `Expert` if None).
    """
    if f.crashed:
        return "collision"
    if not f.on_road:
        return "departure"
    # Judged safe now, the danger can next be called one step later, and the expert then
    # takes over `reaction_steps` after that: the policy may drive one step more than the delay.
    if f.ttc < s.ttc_s or f.gap < s.min_gap_m or not _stops_in_time(f, s, (reaction_steps + 1) * dt):
        return "collision"
    policy_steps = max(reaction_steps + 1, math.ceil(s.min_policy_s / dt - 1e-9))
    expert = expert or Expert()
    recovery_steps = max(1, math.ceil(s.horizon_s / dt - 1e-9))
    for jump, drift in _policy_steering(f, s, dt):
        why = _recovery_fails(f, s, dt, policy_steps, recovery_steps, jump, drift, expert)
        if why is not None:
            return why
    return None


def _stops_in_time(f: Features, s: DangerSettings, reaction_s: float) -> bool:
    """Whether braking at `s.brake_decel` after `reaction_s` of closing in keeps `s.min_gap_m` to the car ahead
    (which keeps its speed)."""
    if f.ttc <= 0 or f.gap <= 0:
        return False
    closing = f.gap / f.ttc  # with the TTC capped (nothing closing in) this is next to nothing
    gap_at_takeover = f.gap - closing * reaction_s
    return gap_at_takeover - closing**2 / (2 * s.brake_decel) >= s.min_gap_m


def _policy_steering(f: Features, s: DangerSettings, dt: float) -> list[tuple[float, float]]:
    """The policy's steering through the delay, as (a jump of the wheel angle at the first step, a change per
    step after it), rad: held as it is; changing either way at the rate that changes the lateral acceleration
    v²·δ/(2l) at `s.policy_jerk_mps3`; and in a bend, jumping to the bend's own wheel angle missed by
    `s.policy_bend_error` of it either way."""
    rate = min(wheel_angle_per_step(s.policy_jerk_mps3, f.speed, f.wheelbase_half, dt), f.max_steering)
    cases = [(0.0, 0.0)]
    if rate > 0:
        cases += [(0.0, -rate), (0.0, rate)]
    bend = bend_wheel_angle(f)
    if s.policy_bend_error > 0 and bend != 0.0:
        current = current_wheel_angle(f)
        for miss in (-s.policy_bend_error, s.policy_bend_error):
            cases.append((bend * (1 + miss) - current, 0.0))
    return cases


def bend_wheel_angle(f: Features) -> float:
    """The wheel angle of a steady turn along the lane's curvature, rad (bicycle model: sin β = κ l)."""
    sin_beta = max(-1.0, min(1.0, f.curvature * f.wheelbase_half))
    return max(-f.max_steering, min(f.max_steering, math.atan(2 * math.tan(math.asin(sin_beta)))))


def current_wheel_angle(f: Features) -> float:
    """The wheel angle that produces the measured yaw rate at the current speed, rad (bicycle model)."""
    if f.speed < MIN_SPEED_MPS or f.wheelbase_half <= 0:
        return 0.0
    sin_beta = max(-1.0, min(1.0, f.yaw_rate * f.wheelbase_half / f.speed))
    angle = math.atan(2 * math.tan(math.asin(sin_beta)))
    return max(-f.max_steering, min(f.max_steering, angle))


def _recovery_fails(f: Features, s: DangerSettings, dt: float, policy_steps: int, recovery_steps: int, jump: float, drift: float, expert: Expert) -> str | None:
    """Play `policy_steps` of the policy (its wheel angle off its current one by `jump` plus `drift` a step,
    for at most `s.policy_change_s`) and `recovery_steps` of the expert forward; why that path fails, or None."""
    lo, hi = f.corridor_lo - s.departure_margin_m, f.corridor_hi + s.departure_margin_m
    # Vehicles alongside are taken to stay where they are: the room to them as offsets.
    side_lo = f.lateral_offset - (f.clear_left - s.side_margin_m)
    side_hi = f.lateral_offset + (f.clear_right - s.side_margin_m)
    substeps = max(1, math.ceil(dt / PREDICTION_STEP_S - 1e-9))
    h = dt / substeps
    lateral, heading_error = f.lateral_offset, f.heading_error
    held = current_wheel_angle(f)
    # A policy that follows the lane corrects its own errors: an excursion lasts at most
    # `policy_change_s`, then the policy steers as it did (what it keeps doing, it shows).
    excursion_steps = max(1, round(s.policy_change_s / dt))
    for i in range(policy_steps + recovery_steps):
        if i < policy_steps:
            excursion = jump + drift * (i + 1) if i < excursion_steps else 0.0
            wheel = _clip(held + excursion, f.max_steering)
        else:
            wheel = expert.steer_at(f, lateral, heading_error) * f.max_steering
        lateral, heading_error, why = _bicycle_steps(f, lateral, heading_error, wheel, h, substeps, (lo, hi), (side_lo, side_hi))
        if why is not None:
            return why
    return None


def _bicycle_steps(
    f: Features, lateral: float, heading_error: float, wheel: float, h: float, n: int, road: tuple[float, float], side: tuple[float, float]
) -> tuple[float, float, str | None]:
    """`n` Euler steps of `h` s of the kinematic bicycle at one wheel angle, in the lane's frame (lateral grows
    rightwards), at constant speed along a lane of constant curvature; the position moves before the heading
    turns, as in highway-env. The lateral offset and heading error after them, and why the path failed on the
    way: "departure" past `road` (the lowest and highest lateral offset), "collision" past `side`; else None."""
    (lo, hi), (side_lo, side_hi) = road, side
    v, curvature = f.speed, f.curvature
    beta = math.atan(0.5 * math.tan(wheel))  # the slip angle and the body's yaw rate hold for the whole wheel angle
    yaw_rate = v * math.sin(beta) / max(f.wheelbase_half, 1e-3)
    for _ in range(n):
        course = heading_error + beta
        along = v * math.cos(course) / max(1e-3, 1.0 - curvature * lateral)
        lateral += v * math.sin(course) * h
        heading_error += (yaw_rate - curvature * along) * h
        if not lo <= lateral <= hi:
            return lateral, heading_error, "departure"
        if not side_lo <= lateral <= side_hi:
            return lateral, heading_error, "collision"
    return lateral, heading_error, None


def _clip(x: float, limit: float) -> float:
    return max(-limit, min(limit, x))
