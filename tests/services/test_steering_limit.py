"""The policy's steering held to the rate the overseer's danger judgement assumes: the limit's size at the
highway's and the racetrack's speeds, and, in a real highway-env drive, a lane-change command's jump of the
branched policy's steering spread over steps the delayed overseer can see coming."""

import dataclasses
import math

import numpy as np
import pytest
from test_overseer import SAFE

from common.driving import wheel_angle_per_step
from services.actor.steering_limit import SteeringLimit, policy_steering_limit


def test_the_limit_follows_the_speed_as_the_overseer_assumes():
    limit = SteeringLimit(jerk_mps3=3.0, dt=0.2)
    highway = dataclasses.replace(SAFE, speed=25.0, max_steering=0.25, wheelbase_half=2.5)
    racetrack = dataclasses.replace(SAFE, speed=10.0, max_steering=math.pi / 4, wheelbase_half=2.5)
    # 3 m/s³ · 2·2.5 m / v² · 0.2 s of wheel angle, over the wheel angle at full lock
    assert limit.max_change(highway) == pytest.approx(3 * 5 / 625 * 0.2 / 0.25) == pytest.approx(0.0192)  # of full lock
    assert limit.max_change(racetrack) == pytest.approx(3 * 5 / 100 * 0.2 / (math.pi / 4))  # 0.038
    # the same number the danger judgement plays forward
    assert limit.max_change(highway) * 0.25 == pytest.approx(wheel_angle_per_step(3.0, 25.0, 2.5, 0.2))
    # a jump of half of full lock is spread: 0.0192 a step, either way, from where the steering was
    assert limit.apply(0.45, previous=-0.04, features=highway) == pytest.approx(-0.04 + 0.0192)
    assert limit.apply(-0.45, previous=-0.04, features=highway) == pytest.approx(-0.04 - 0.0192)
    assert limit.apply(-0.03, previous=-0.04, features=highway) == pytest.approx(-0.03)  # within the limit: as wanted


def test_no_limit_where_the_overseer_assumes_held_steering():
    assert policy_steering_limit(0.0, 5.0) is None  # the truck's profile
    assert policy_steering_limit(3.0, 4.0) == SteeringLimit(3.0, 0.25)
    with pytest.raises(ValueError, match="positive"):
        SteeringLimit(-1.0, 0.2)


def test_a_jumpy_policy_is_held_in_a_real_highway_drive():
    from common.oversight import OverseerSettings
    from common.world import WorldSettings
    from services.actor.actor import Actor, LocalOverseerLink
    from services.actor.highway import highway_vehicle
    from services.overseer.overseer import Overseer

    class Jumpy:
        """Steers ±0.45 of full lock, switching every 3 steps: a branched policy changing branch."""

        version = 0

        def __init__(self):
            self.t = 0

        def act(self, _inputs):
            self.t += 1
            return np.array([0.45 if (self.t // 3) % 2 else -0.45, 0.0], dtype=np.float32)

    steps = []
    vehicle = highway_vehicle(WorldSettings(scenario="highway", seed=3))
    limit = policy_steering_limit(OverseerSettings().danger.policy_jerk_mps3, vehicle.control_hz)
    actor = Actor("car-0", vehicle, Jumpy(), LocalOverseerLink(Overseer(), "car-0"), on_step=steps.append, steering_limit=limit)
    try:
        metrics = actor.run(40.0)
    finally:
        vehicle.disconnect()
    applied = np.array([float(s["applied"][0]) for s in steps])
    policy = np.array([s["step"].driver == 0 for s in steps])
    allowed = np.array([limit.max_change(s["features"]) for s in steps])
    change = np.abs(np.diff(applied, prepend=0.0))
    first = np.array([s["features"].step == 0 for s in steps])
    held = policy & ~first
    assert held.sum() > 50
    assert (change[held] <= allowed[held] + 1e-6).all()
    # It reverses every 3 steps, so from a reversal it gains at most 3 allowed changes (the largest
    # allowed is 0.10 a step, after the expert has braked to 11 m/s): the ±0.45 never reaches the wheels.
    assert np.abs(applied[held]).max() <= 3 * allowed[held].max() + 1e-6 < 0.45
    assert metrics.crashes + metrics.departures == 0
