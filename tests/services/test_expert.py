"""The expert π* drives each scenario for 10 simulated minutes with no crash and no departure, and yields a
lane change to a vehicle alongside in the target lane."""

import dataclasses

import pytest

from common.driving import COMMAND_FOLLOW, COMMAND_LEFT, COMMAND_RIGHT, Features
from common.oversight import ExpertSettings
from services.actor.highway import DrivingEnv, WorldSettings
from services.overseer.expert import Expert, aimed_offset

FOLLOW_STEP = Features(
    step=10, sim_time=2.0, distance=50.0, speed=25.0, command=COMMAND_FOLLOW, lateral_offset=0.0, heading_error=0.0, lane_width=4.0,
    corridor_lo=-2.0, corridor_hi=2.0, curvature=0.0, gap=200.0, ttc=100.0, clear_left=10.0, clear_right=10.0, on_road=True, crashed=False,
    x=50.0, y=0.0, heading=0.0, yaw_rate=0.0, target_speed=25.0, max_steering=0.4, wheelbase_half=2.5,
)  # fmt: skip
"""A step of steady lane following on a straight 4 m highway lane."""


@pytest.mark.parametrize("scenario", ["racetrack", "highway"])
def test_expert_drives_ten_minutes_over_seeds_without_failure(scenario):
    seeds, seconds = (11, 12, 13), 200.0  # 3 x 200 s = 10 simulated minutes
    expert = Expert()
    driven, max_follow_offset, lane_changes = 0.0, 0.0, 0
    for seed in seeds:
        env = DrivingEnv(WorldSettings(scenario=scenario, seed=seed, episode_seconds=seconds))
        _, info = env.reset()
        previous = 0
        while True:
            f = info["features"]
            _, _, terminated, truncated, info = env.step(expert.act(f))
            g = info["features"]
            if g.command == 0:
                max_follow_offset = max(max_follow_offset, abs(g.lateral_offset))
            lane_changes += previous == 0 and g.command != 0
            previous = g.command
            if terminated or truncated:
                break
        env.close()
        assert info["end_reason"] == "time_limit", (seed, info["end_reason"])
        driven += g.sim_time
    assert driven == pytest.approx(600.0)
    assert max_follow_offset < 0.8  # well inside the lane (half-widths: 2 m highway, 2.5 m racetrack)
    if scenario == "highway":
        assert lane_changes >= 10


# -- yielding a lane change to a vehicle alongside in the target lane ---------------------------------------------


def _changing_right(lateral_offset: float, clear_right: float, **kw) -> Features:
    """A step of a right lane change on a 4 m lane (the corridor spans both lanes), the car `lateral_offset` from the target lane's centre."""
    return dataclasses.replace(
        FOLLOW_STEP, command=COMMAND_RIGHT, lateral_offset=lateral_offset, lane_width=4.0, corridor_lo=-6.0, corridor_hi=2.0, clear_right=clear_right, **kw
    )


def test_the_expert_keeps_to_the_lane_it_leaves_while_a_vehicle_is_alongside_in_the_target_lane():
    # still in the source lane (4 m left of the target's centre), a car 2.2 m away on the right: aim at the source lane
    assert aimed_offset(_changing_right(-4.0, clear_right=2.2), -4.0, 3.0) == pytest.approx(0.0)
    assert aimed_offset(_changing_right(-3.0, clear_right=2.2), -3.0, 3.0) == pytest.approx(1.0)
    # the target side clear (nothing, or a car two lanes over), or already across the line: on with the change
    assert aimed_offset(_changing_right(-4.0, clear_right=10.0), -4.0, 3.0) == -4.0
    assert aimed_offset(_changing_right(-4.0, clear_right=6.0), -4.0, 3.0) == -4.0
    assert aimed_offset(_changing_right(-1.9, clear_right=0.5), -1.9, 3.0) == -1.9
    # off (0), following a lane, or a corridor of one lane (a truck's route command): as before
    assert aimed_offset(_changing_right(-4.0, clear_right=2.2), -4.0, 0.0) == -4.0
    assert aimed_offset(dataclasses.replace(_changing_right(-4.0, clear_right=2.2), command=COMMAND_FOLLOW), -4.0, 3.0) == -4.0
    assert aimed_offset(dataclasses.replace(_changing_right(-4.0, clear_right=2.2), corridor_lo=-2.0), -4.0, 3.0) == -4.0
    # to the left it mirrors
    left = dataclasses.replace(_changing_right(4.0, clear_right=10.0), command=COMMAND_LEFT, corridor_lo=-2.0, corridor_hi=6.0, clear_left=2.2)
    assert aimed_offset(left, 4.0, 3.0) == pytest.approx(0.0)
    # and the expert's steering follows the aim: straight on in the source lane's centre, not a swerve right
    expert = Expert(ExpertSettings(yield_clearance_m=3.0))
    assert expert.steer(_changing_right(-4.0, clear_right=2.2)) == pytest.approx(expert.steer(FOLLOW_STEP))
    assert Expert(ExpertSettings(yield_clearance_m=0.0)).steer(_changing_right(-4.0, clear_right=2.2)) > 0.03  # right, gently at 25 m/s


def test_on_highway_env_a_lane_change_into_a_car_coming_up_alongside_crashes_unless_the_expert_yields():
    """The failure past the overseer found on the test bank (a CoL policy had slowed to 12 m/s; the expert took
    over and changed lanes into a car at 21 m/s coming up from behind), rebuilt: the ego at 13 m/s, commanded
    right, one car 3 m behind in the target lane at 21 m/s, the expert driving (no brake)."""
    assert _cut_in_from_behind(yield_clearance_m=0.0) == "crash"
    assert _cut_in_from_behind(yield_clearance_m=3.0) == "no crash"


def _cut_in_from_behind(yield_clearance_m: float, behind_m: float = 3.0, seconds: float = 4.0) -> str:
    env = DrivingEnv()
    try:
        env.reset(seed=1)
        road, ego = env._env.unwrapped.road, env._env.unwrapped.vehicle
        source = ego.lane_index[2]
        target_index = (*ego.lane_index[:2], source + 1)
        assert source + 1 < env.settings.lanes, "seed 1 starts the ego left of the rightmost lane"
        other = next(v for v in road.vehicles if v is not ego)
        road.vehicles[:] = [ego, other]
        lane = road.network.get_lane(target_index)
        s = lane.local_coordinates(ego.position)[0] - behind_m
        other.lane_index = other.target_lane_index = target_index
        other.lane, other.position, other.heading = lane, lane.position(s, 0.0), lane.heading_at(s)
        ego.speed, other.speed, other.target_speed = 13.0, 21.0, 21.0
        route = env._route
        route.command, route.source_lane, route.target_lane, route.command_since = COMMAND_RIGHT, source, source + 1, 0.0
        expert = Expert(ExpertSettings(yield_clearance_m=yield_clearance_m))
        f = env._features()
        for _ in range(round(seconds * env.settings.policy_hz)):
            action = expert.act(f)
            action[1] = 0.0
            f = env.step(action)[4]["features"]
            if f.crashed:
                return "crash"
        return "no crash"
    finally:
        env.close()
