"""The delay-aware danger judgement p_c (services/overseer/danger.py): hand-made features,
a slide in a real highway-env bend that the expert can only save if it reacts at once, and
judgements recorded before the judgement was made five times cheaper, made again to the bit."""

import dataclasses
import importlib.util
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from common.driving import Features
from common.oversight import DangerSettings, DelaySettings
from common.world import WorldSettings
from services.actor.highway import DrivingEnv
from services.overseer.danger import bend_wheel_angle, current_wheel_angle, judge_danger
from services.overseer.expert import Expert, _clip

DT = 0.2
HELD = DangerSettings(policy_jerk_mps3=0.0, policy_bend_error=0.0)
"""Only the policy's current steering, held through the delay."""
RACETRACK = Features(
    step=0,
    sim_time=0.0,
    distance=0.0,
    speed=10.0,
    command=0,
    lateral_offset=0.0,
    heading_error=0.0,
    lane_width=5.0,
    corridor_lo=-2.5,
    corridor_hi=2.5,
    curvature=0.0,
    gap=200.0,
    ttc=100.0,
    clear_left=10.0,
    clear_right=10.0,
    on_road=True,
    crashed=False,
    x=0.0,
    y=0.0,
    heading=0.0,
    yaw_rate=0.0,
    target_speed=10.0,
    max_steering=math.pi / 4,
    wheelbase_half=2.5,
)
HIGHWAY = dataclasses.replace(RACETRACK, speed=25.0, target_speed=25.0, lane_width=4.0, corridor_lo=-2.0, corridor_hi=2.0, max_steering=0.25)


def fixed_horizon_judgement(f: Features, horizon_s: float = 0.8) -> str | None:
    """The lane-departure part of the p_c this module replaced: the yaw rate extrapolated
    for a fixed 0.8 s whatever the delay, the lateral speed taken as v sin(heading error)."""
    lateral, heading_error = f.lateral_offset, f.heading_error
    for _ in range(int(round(horizon_s / 0.05)) + 1):
        if not f.corridor_lo <= lateral <= f.corridor_hi:
            return "departure"
        heading_error += (f.yaw_rate - f.curvature * f.speed) * 0.05
        lateral += f.speed * math.sin(heading_error) * 0.05
    return None


def yaw_rate_of(f: Features, wheel_angle: float) -> float:
    """The bicycle model's yaw rate at a wheel angle."""
    return f.speed * math.sin(math.atan(0.5 * math.tan(wheel_angle))) / f.wheelbase_half


def test_the_wheel_angle_is_read_back_from_the_yaw_rate():
    for angle in (-0.6, -0.1, 0.0, 0.3):
        f = dataclasses.replace(RACETRACK, yaw_rate=yaw_rate_of(RACETRACK, angle))
        assert current_wheel_angle(f) == pytest.approx(angle, abs=1e-9)
    # a steady turn on a 20 m radius: sin β = l κ = 0.125, so δ = atan(2 tan β) = 0.247 rad
    assert bend_wheel_angle(dataclasses.replace(RACETRACK, curvature=0.05)) == pytest.approx(0.2475, abs=1e-3)
    assert current_wheel_angle(dataclasses.replace(RACETRACK, speed=0.0, yaw_rate=1.0)) == 0.0


def test_a_slide_with_no_heading_error_is_seen_through_the_slip_angle():
    # Over-steering in a left bend (κ = -0.05 at 10 m/s needs -0.5 rad/s): yaw -0.73 rad/s, no
    # heading error, yet the car moves left at v sin β = 1.8 m/s. Ignoring the slip, the old
    # look-ahead puts it at -1.94 m after 0.8 s, inside the lane; it is out in 0.7 s.
    f = dataclasses.replace(RACETRACK, lateral_offset=-1.3, curvature=-0.05, yaw_rate=-0.73)
    assert fixed_horizon_judgement(f) is None
    assert judge_danger(f, HELD, DT, reaction_steps=3) == "departure"
    # reacting at once, the expert turns it round in time (the slip works for it too)
    assert judge_danger(f, HELD, DT, reaction_steps=0) is None


def test_the_look_ahead_grows_with_the_reaction_delay():
    f = dataclasses.replace(RACETRACK, lateral_offset=0.5, heading_error=0.12)  # drifting right at 1.2 m/s
    steps = [HELD.reaction_steps(DelaySettings(seconds=d), DT) for d in (0.0, 0.5, 1.0, 1.5, 2.0)]
    assert steps == [1, 3, 5, 8, 10]  # confirmation takes a step even with no delay
    verdicts = [judge_danger(f, HELD, DT, reaction_steps=n) for n in steps]
    # 1.2 m/s for n + 1 steps, then the turn back: past the 2.5 m half-lane only after 1.5 s or more
    assert verdicts == [None, None, None, "departure", "departure"]


def test_a_jittered_delay_is_planned_at_its_90th_percentile():
    jittered = DelaySettings(seconds=0.5, jitter=0.5)
    assert HELD.reaction_steps(jittered, DT) == 5  # 0.5 s · e^(0.5 · 1.2816) = 0.95 s
    assert dataclasses.replace(HELD, delay_z=0.0).reaction_steps(jittered, DT) == 3
    assert HELD.reaction_steps(DelaySettings(steps=4), DT) == 4


def test_braking_that_starts_after_the_delay_must_stop_short():
    # closing on a stopped car at 25 m/s: 4 steps (0.8 s) of the policy = 20 m, then 62.5 m of braking at 5 m/s²
    near = dataclasses.replace(HIGHWAY, gap=84.0, ttc=84.0 / 25.0)
    far = dataclasses.replace(HIGHWAY, gap=85.0, ttc=85.0 / 25.0)
    assert judge_danger(near, HELD, DT, reaction_steps=3) == "collision"
    assert judge_danger(far, HELD, DT, reaction_steps=3) is None
    # with no delay the same gap is ample; a car ahead keeping the pace is never a threat
    assert judge_danger(near, HELD, DT, reaction_steps=0) is None
    assert judge_danger(dataclasses.replace(HIGHWAY, gap=10.0, ttc=100.0), HELD, DT, reaction_steps=3) is None


def test_drifting_towards_a_car_alongside_is_a_collision():
    f = dataclasses.replace(RACETRACK, heading_error=0.1, clear_right=1.2)  # 1 m/s towards it, 0.5 m margin
    assert judge_danger(f, HELD, DT, reaction_steps=3) == "collision"
    assert judge_danger(dataclasses.replace(f, clear_right=10.0, clear_left=1.6), HELD, DT, reaction_steps=3) is None


@pytest.mark.parametrize(
    "case",
    [
        dict(base=RACETRACK, lateral_offset=0.4, heading_error=0.03),  # straight, a little off-centre
        dict(base=RACETRACK, lateral_offset=-0.3, curvature=-0.05, heading_error=0.125, yaw_rate=-0.5),  # steady left bend
        dict(base=RACETRACK, lateral_offset=0.3, curvature=0.0667, heading_error=-0.17, yaw_rate=0.667),  # tight right bend
        dict(base=HIGHWAY, lateral_offset=0.3, heading_error=-0.005, yaw_rate=0.01),  # highway lane keeping
    ],
)
def test_clean_lane_keeping_is_not_in_danger(case):
    """What the expert's own driving looks like (its steady turn points the body inside the
    bend by the slip angle), under the default settings: no false alarm."""
    f = dataclasses.replace(case.pop("base"), **case)
    steps = DangerSettings().reaction_steps(DelaySettings(), DT)
    assert judge_danger(f, DangerSettings(), DT, reaction_steps=steps) is None


def test_the_policy_may_be_assumed_to_keep_changing_its_steering():
    # Straight on the highway, 1.6 m right of centre: holding its steering the car stays there;
    # easing right at 3 m/s³ of lateral jerk through the 0.8 s, it is past the lane edge before
    # the expert has turned it round.
    f = dataclasses.replace(HIGHWAY, lateral_offset=1.6)
    assert judge_danger(f, HELD, DT, reaction_steps=3) is None
    assert judge_danger(f, dataclasses.replace(HELD, policy_jerk_mps3=2.0), DT, reaction_steps=3) is None
    assert judge_danger(f, dataclasses.replace(HELD, policy_jerk_mps3=3.0), DT, reaction_steps=3) == "departure"
    # the same in a mirror
    mirrored = dataclasses.replace(f, lateral_offset=-1.6)
    assert judge_danger(mirrored, dataclasses.replace(HELD, policy_jerk_mps3=3.0), DT, reaction_steps=3) == "departure"


def test_an_excursion_of_the_policy_lasts_policy_change_s_whatever_the_delay():
    # 0.8 m off the highway's centre: with a 1 s delay (5 steps) a 0.8 s excursion leaves room,
    # one lasting the whole delay does not; after 1.6 s (8 steps) even the drift it left is too much
    f = dataclasses.replace(HIGHWAY, lateral_offset=0.8)
    eased = dataclasses.replace(HELD, policy_jerk_mps3=3.0)
    endless = dataclasses.replace(eased, policy_change_s=10.0)
    assert [judge_danger(f, eased, DT, reaction_steps=n) for n in (3, 5, 8)] == [None, None, "departure"]
    assert [judge_danger(f, endless, DT, reaction_steps=n) for n in (3, 5, 8)] == [None, "departure", "departure"]


def test_a_vehicle_may_be_taken_to_steer_on_longer_than_the_delay():
    # drifting 1.2 m/s towards the edge 2 m away: 4 steps of it are recoverable, 2 s are not
    f = dataclasses.replace(RACETRACK, lateral_offset=0.5, heading_error=0.12)
    assert [judge_danger(f, dataclasses.replace(HELD, min_policy_s=m), DT, reaction_steps=3) for m in (0.0, 1.6, 2.0)] == [None, None, "departure"]


def test_in_a_bend_the_policy_may_be_assumed_to_miss_the_steering_it_needs():
    # A steady left bend driven cleanly, 1 m outside the centre line: steering half of what the
    # bend needs through the delay leaves room for the expert; a quarter of it does not.
    f = dataclasses.replace(RACETRACK, lateral_offset=1.0, curvature=-0.05, heading_error=0.125, yaw_rate=-0.5)
    assert judge_danger(f, HELD, DT, reaction_steps=3) is None
    assert judge_danger(f, dataclasses.replace(HELD, policy_bend_error=0.5), DT, reaction_steps=3) is None
    assert judge_danger(f, dataclasses.replace(HELD, policy_bend_error=0.75), DT, reaction_steps=3) == "departure"
    # on a straight there is no bend to miss
    straight = dataclasses.replace(RACETRACK, lateral_offset=1.0)
    assert judge_danger(straight, dataclasses.replace(HELD, policy_bend_error=1.0), DT, reaction_steps=3) is None


def slide_in_a_bend(policy_steps: int, steer: float = -0.45):
    """The racetrack's first left bend (inner lane, 20 m radius, the inner edge is the road's
    edge), the car placed 1 m inside the centre line and over-steering at `steer`: the step it
    is judged at, then the policy keeps steering for `policy_steps` before the expert drives.
    Returns the judged features and how the drive ended."""
    env = DrivingEnv(WorldSettings(scenario="racetrack", seed=1))  # seed 1 starts in the inner lane
    env.reset()
    world = env._env.unwrapped
    lane = world.road.network.get_lane(("b", "c", 0))
    world.vehicle.position = lane.position(5.0, -1.0)
    world.vehicle.heading = lane.heading_at(5.0)
    _, _, _, _, info = env.step(np.array([steer, 0.0], dtype=np.float32))
    judged = f = info["features"]
    expert = Expert()
    for i in range(policy_steps + 10):
        action = np.array([steer, 0.0], dtype=np.float32) if i < policy_steps else expert.act(f)
        _, _, terminated, _, info = env.step(action)
        f = info["features"]
        if terminated:
            break
    env.close()
    return judged, info["end_reason"]


def test_a_slide_the_old_look_ahead_let_through_departs_unless_the_expert_reacts_at_once():
    judged, _ = slide_in_a_bend(policy_steps=0)
    assert judged.curvature == pytest.approx(-0.05) and judged.lateral_offset == pytest.approx(-1.36, abs=0.02)
    assert judged.heading_error == pytest.approx(-0.04, abs=0.01) and judged.yaw_rate == pytest.approx(-0.73, abs=0.01)
    assert fixed_horizon_judgement(judged) is None
    steps = HELD.reaction_steps(DelaySettings(seconds=0.5), DT)
    assert judge_danger(judged, HELD, DT, reaction_steps=steps) == "departure"
    # the world agrees: the expert taking over now keeps the car on the road; after the
    # delay (the policy steering on for 3 more steps) it is too late
    assert slide_in_a_bend(policy_steps=0)[1] is None
    assert slide_in_a_bend(policy_steps=steps)[1] == "departure"


# -- the fast judgement is the same function --------------------------------------------------

DATA = Path(__file__).resolve().parents[1] / "data"
_spec = importlib.util.spec_from_file_location("make_danger_judgements", DATA / "make_danger_judgements.py")
recorder = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(recorder)
RECORDED = json.loads((DATA / "danger_judgements.json").read_text())


def test_the_judgements_recorded_before_the_rewrite_are_made_to_the_bit():
    """800 made-up steps (car and truck profiles, straight and in bends, safe and not) judged
    by the code of commit d908a8d: the same reasons, the expert's very action and steering."""
    now = recorder.judgements(recorder.made_up_steps())
    assert len(now) == len(RECORDED) == 800
    assert sum(j[2] is None for j in RECORDED) > 150 and {j[2] for j in RECORDED} == {None, "departure", "collision"}
    assert now == RECORDED


@pytest.mark.parametrize("x", [-2.0, -1.0, -0.5, -0.0, 0.0, 0.25, 1.0, 3.5, -math.inf, math.inf, 2, -3])
def test_the_expert_clips_as_numpy_does(x):
    assert _clip(x, -1.0, 1.0) == float(np.clip(x, -1.0, 1.0)) and type(_clip(x, -1.0, 1.0)) is float
    assert math.isnan(_clip(math.nan, -1.0, 1.0))


def test_a_judgement_costs_a_tenth_of_a_millisecond():
    """The overseer judges every step of every actor inside the verdict's round trip: the least of
    five timings of 100 made-up steps, on the car profile (the code of d908a8d took 0.4 ms a step)."""
    steps = [Features(**d) for d in recorder.made_up_steps(100)]
    s, expert = DangerSettings(), Expert()

    def judge_all() -> float:
        start = time.perf_counter()
        for f in steps:
            judge_danger(f, s, DT, 3, expert)
            expert.act(f)
        return (time.perf_counter() - start) / len(steps)

    assert min(judge_all() for _ in range(5)) < 0.15e-3
