"""The pybullet truck among pedestrians, over real simulated episodes."""

import math

import numpy as np
import pytest

from common.driving import (
    TRUCK_COMMAND_NAMES,
    TRUCK_CROSS,
    TRUCK_PATH,
    TRUCK_PEDESTRIAN,
    ActionError,
)
from common.oversight import overseer_profile
from services.actor.truck_sim import TruckSimEnv, truck_sim_vehicle
from services.actor.truck_sim_settings import TruckSimSettings
from services.lab.proofs.truck_sim_bench import measure_steps_per_second
from services.overseer.expert import Expert
from services.overseer.overseer import Overseer

TRUCK = overseer_profile("truck")


@pytest.fixture(scope="module")
def path_env():
    env = TruckSimEnv(TruckSimSettings(scenario="path", seed=1))
    yield env
    env.close()


def drive(env, act, seconds: float, seed: int | None = None):
    """Run one episode for `seconds` with `act(features) -> action`; the features seen and the end."""
    _, info = env.reset(seed=seed)
    seen = [info["features"]]
    for _ in range(round(seconds * env.settings.policy_hz)):
        _, _, terminated, truncated, info = env.step(act(info["features"]))
        seen.append(info["features"])
        if terminated or truncated:
            break
    return seen, info["end_reason"]


def test_observation_is_camera_speed_and_command_with_the_stack_padded_at_reset(path_env):
    obs, info = path_env.reset(seed=1)
    assert set(obs) == {"frames", "speed", "command"}
    assert obs["frames"].shape == (4, 84, 84) and obs["frames"].dtype == np.uint8
    assert all(np.array_equal(obs["frames"][0], obs["frames"][i]) for i in range(4))
    assert obs["frames"].std() > 20  # a picture: sky, ground, path, lines
    assert obs["speed"].dtype == np.float32 and obs["speed"] == pytest.approx(1.75, abs=0.05)
    assert obs["command"] == TRUCK_PATH and info["end_reason"] is None
    f = info["features"]
    assert (f.step, f.sim_time, f.distance) == (0, 0.0, 0.0) and f.on_road and not f.crashed
    assert abs(f.lateral_offset) < 0.01 and abs(f.heading_error) < 0.01
    assert (f.wheelbase_half, f.max_steering, f.target_speed) == (pytest.approx(0.1625), 0.45, 1.75)
    for _ in range(3):
        nxt, *_ = path_env.step(np.array([0.0, 0.0]))
        np.testing.assert_array_equal(nxt["frames"][:-1], obs["frames"][1:])
        assert not np.array_equal(nxt["frames"][-1], obs["frames"][-1])  # it moved on
        obs = nxt


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [1.5, 0.0], [0.0, 0.5], [0.0, -1.0], [0.1], [[0.0, 0.0]]])
def test_illegal_actions_are_refused_before_the_simulator(path_env, bad):
    path_env.reset(seed=1)
    before = path_env.ego_position
    with pytest.raises(ActionError):
        path_env.step(bad)
    assert path_env.ego_position == before
    _, _, _, _, info = path_env.step(np.array([0.0, 0.0]))
    assert info["features"].step == 1  # the refused action was no step


def test_same_seed_same_frames_and_features_and_two_worlds_do_not_interfere():
    a, b = (TruckSimEnv(TruckSimSettings(scenario="cross", seed=5)) for _ in range(2))
    expert = Expert(TRUCK.expert)
    oa, ia = a.reset()
    a.reset(seed=8)  # another episode in between must not leak into the next
    oa, ia = a.reset(seed=5)
    ob, ib = b.reset()
    for _ in range(15):  # interleaved in one process
        oa, _, _, _, ia = a.step(expert.act(ia["features"]))
        ob, _, _, _, ib = b.step(expert.act(ib["features"]))
    np.testing.assert_array_equal(oa["frames"], ob["frames"])
    assert ia["features"] == ib["features"] and a.episode == b.episode == 5
    a.close(), b.close()


def test_each_episode_takes_its_scenario_from_its_seed():
    env = TruckSimEnv(TruckSimSettings(scenario="mixed", seed=10))
    commands = [env.reset()[0]["command"] for _ in range(4)]
    assert env.episode == 13
    assert commands == [10 % 4, 11 % 4, 12 % 4, 13 % 4]
    assert env.reset(seed=7)[0]["command"] == 7 % 4 and env.episode == 7
    env.close()
    assert TruckSimSettings(scenario="cross").command_for(12) == TRUCK_CROSS
    with pytest.raises(ValueError, match="unknown scenario"):
        TruckSimSettings(scenario="moon").resolved()
    with pytest.raises(ValueError, match="multiple"):
        TruckSimSettings(physics_hz=12.0).resolved()


def test_brake_stops_without_reversing_and_the_controller_regains_the_target_speed(path_env):
    _, info = path_env.reset(seed=3)
    expert = Expert(TRUCK.expert)
    for _ in range(5):  # 1 s: 4 m/s² stops 1.75 m/s in 0.44 s
        _, _, _, _, info = path_env.step(np.array([expert.act(info["features"])[0], 1.0]))
    f = info["features"]
    assert abs(f.speed) < 0.02
    stopped_at, heading = path_env.ego_position, f.heading
    for _ in range(5):
        before = path_env.ego_position
        _, _, _, _, info = path_env.step(np.array([0.0, 1.0]))
        after = path_env.ego_position
        # Along the heading (clockwise angles, y mirrored): never backwards.
        assert (after[0] - before[0]) * math.cos(heading) + (after[1] - before[1]) * math.sin(heading) > -1e-3
        assert info["features"].speed > -0.02
    assert math.dist(path_env.ego_position, stopped_at) < 0.005
    for _ in range(15):  # 3 s at 1 m/s²
        _, _, _, _, info = path_env.step(np.array([expert.act(info["features"])[0], 0.0]))
    assert info["features"].speed == pytest.approx(1.75, abs=0.05)


def test_signs_follow_highway_env_steer_right_is_clockwise_and_to_the_right(path_env):
    _, info = path_env.reset(seed=4)
    start = info["features"]
    for _ in range(3):
        _, _, _, _, info = path_env.step(np.array([0.5, 0.0]))
    f = info["features"]
    assert f.yaw_rate > 0.5 and f.heading_error > 0.2 and f.lateral_offset > start.lateral_offset + 0.05
    assert f.heading - start.heading > 0.2
    # Following the path, the truck turns as the path bends: yaw rate = curvature × speed.
    expert = Expert(TRUCK.expert)
    seen, _ = drive(path_env, expert.act, 40.0, seed=1)
    turn = np.array([f.yaw_rate for f in seen[5:]])
    bend = np.array([f.curvature * f.speed for f in seen[5:]])
    assert np.ptp(bend) > 0.3 and np.abs(turn - bend).mean() < 0.05


def test_leaving_the_path_ends_the_episode_with_departure(path_env):
    seen, end = drive(path_env, lambda f: np.array([1.0, 0.0]), 10.0, seed=2)
    assert end == "departure" and not seen[-1].on_road
    assert abs(seen[-1].lateral_offset) > 0.8 and seen[-1].sim_time < 3.0


def test_running_into_a_pedestrian_ends_the_episode_with_crash():
    env = TruckSimEnv(TruckSimSettings(scenario="pedestrian", seed=2))
    expert = Expert(TRUCK.expert)
    seen, end = drive(env, lambda f: np.array([expert.act(f)[0], 0.0]), 20.0)  # steers, never brakes
    env.close()
    assert end == "crash" and seen[-1].crashed and seen[-1].on_road
    assert seen[-2].gap < 0.5 and seen[-2].ttc < 0.5


@pytest.mark.parametrize("scenario", TRUCK_COMMAND_NAMES)
def test_the_truck_expert_drives_each_scenario_for_a_minute(scenario):
    env = TruckSimEnv(TruckSimSettings(scenario=scenario, seed=3, episode_seconds=60.0))
    expert = Expert(TRUCK.expert)
    actions = []
    seen, end = drive(env, lambda f: actions.append(expert.act(f)) or actions[-1], 60.0)
    env.close()
    offset = max(abs(f.lateral_offset) for f in seen)
    print(f"{scenario}: max |lateral offset| {offset:.3f} m, min gap {min(f.gap for f in seen):.2f} m, {seen[-1].distance:.0f} m")
    assert end == "time_limit" and seen[-1].sim_time == pytest.approx(60.0)
    assert offset < 0.1  # the path is 1.6 m wide, the truck 0.3 m
    assert all(f.command == TRUCK_COMMAND_NAMES.index(scenario) for f in seen)
    braked = [a[1] == 1.0 for a in actions]
    if scenario in ("path", "confront"):
        assert not any(braked) and seen[-1].distance > 100  # nobody in the way: 1.75 m/s throughout
    if scenario == "pedestrian":
        assert min(f.gap for f in seen) >= TRUCK.danger.min_gap_m
        assert 30 < seen[-1].distance < 85  # held back to walking pace
    if scenario == "cross":
        # It brakes for each crossing and drives on once the person has passed.
        starts = [i for i in range(1, len(braked)) if braked[i] and not braked[i - 1]]
        assert len(starts) >= 3
        assert all(max(f.speed for f in seen[i : i + 25]) > 1.5 for i in starts[:-1])
        assert min(f.gap for f in seen) > 0.5 and seen[-1].distance > 70


@pytest.mark.parametrize("seed", [4, 7])
@pytest.mark.parametrize("scenario", TRUCK_COMMAND_NAMES)
def test_the_delayed_overseer_keeps_a_careless_driver_safe(scenario, seed):
    """A driver that never steers and never brakes, under a 0.5 s overseer: nothing gets past."""
    env = TruckSimEnv(TruckSimSettings(scenario=scenario, seed=seed, episode_seconds=60.0))
    overseer = Overseer(TRUCK)
    assert overseer.settings.delay.seconds == 0.5
    takeovers, driving = 0, False

    def act(f):
        nonlocal takeovers, driving
        verdict = overseer.judge("truck-0", env.episode, f)
        takeovers += verdict.takeover and not driving
        driving = verdict.takeover
        return verdict.action if verdict.takeover else np.zeros(2, np.float32)

    seen, end = drive(env, act, 60.0)
    env.close()
    print(f"{scenario}: {takeovers} takeovers, max |lateral offset| {max(abs(f.lateral_offset) for f in seen):.2f} m")
    assert end == "time_limit" and not any(f.crashed for f in seen) and all(f.on_road for f in seen)
    assert takeovers >= 5


def pixel(env, s: float, d: float, z: float = 0.0) -> tuple[int, int]:
    """(row, column) where the ego camera sees the point at arc length s, offset d, height z."""
    view, projection = (np.asarray(m).reshape(4, 4).T for m in env._camera_matrices())
    x, y = env._path.point(s, d)
    clip = projection @ view @ np.array([x, y, z, 1.0])
    u, v = clip[:2] / clip[3]
    size = env.settings.frame_size
    return int((1 - v) / 2 * size), int((u + 1) / 2 * size)


def test_the_camera_sees_the_edge_lines():
    env = TruckSimEnv(TruckSimSettings(scenario="path", seed=6))
    obs, _ = env.reset()
    frame, half = obs["frames"][-1].astype(float), env.settings.path_width / 2

    def brightest_near(row, col):
        return frame[max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2].max()

    ahead = env._s + np.linspace(2.0, 3.5, 6)
    for side in (-1, 1):
        line = [brightest_near(*pixel(env, s, side * (half - 0.03))) for s in ahead]
        surface = [frame[pixel(env, s, side * (half - 0.35))] for s in ahead]
        assert np.mean(line) > np.mean(surface) + 40, (side, line, surface)
    env.close()


def test_the_camera_sees_a_pedestrian_ahead():
    """The same seed puts the truck at the same place; only the person ahead differs."""
    frames = {}
    for scenario in ("path", "pedestrian"):
        env = TruckSimEnv(TruckSimSettings(scenario=scenario, seed=9))
        obs, info = env.reset()
        frames[scenario] = obs["frames"][-1].astype(int)
        if scenario == "pedestrian":
            assert 2.0 < info["features"].gap < 4.5
            walker = env._crowd.active[0]
            feet, chest = pixel(env, walker.s, walker.d), pixel(env, walker.s, walker.d, 1.2)
        env.close()
    differs = np.abs(frames["pedestrian"] - frames["path"]) > 30
    rows, cols = np.nonzero(differs)
    assert differs.sum() > 40  # a person 3 m away is tens of pixels
    assert rows.min() <= chest[0] and rows.max() == pytest.approx(feet[0], abs=2)  # upright, standing on the path
    assert cols.mean() == pytest.approx(feet[1], abs=3)
    assert frames["pedestrian"][differs].mean() < frames["path"][differs].mean() - 60  # dark clothes


def test_road_lines_are_the_painted_lines_in_the_features_frame(path_env):
    _, info = path_env.reset(seed=5)
    lines = path_env.road_lines()
    assert len(lines) == 3 and all(line.dtype == np.float32 and line.shape[1] == 2 for line in lines)
    assert all(np.allclose(line[0], line[-1]) for line in lines)  # closed loops
    f = info["features"]
    here = np.array([f.x, f.y])
    nearest = [np.linalg.norm(line - here, axis=1).min() for line in lines]
    assert nearest == pytest.approx([0.8, 0.0, 0.8], abs=0.03)
    # The edges lie on either side of the truck, square to its heading.
    forward = np.array([math.cos(f.heading), math.sin(f.heading)])
    sides = []
    for line in (lines[0], lines[2]):
        offset = line[np.linalg.norm(line - here, axis=1).argmin()] - here
        sides.append(forward[0] * offset[1] - forward[1] * offset[0])
        assert abs(forward @ offset) < 0.05
    assert sides[0] * sides[1] < 0 and abs(sides[0]) == pytest.approx(0.8, abs=0.03)
    other = TruckSimEnv(TruckSimSettings(scenario="cross", seed=99))
    assert all(np.array_equal(a, b) for a, b in zip(lines, other.road_lines()))  # one track, one map
    other.close()


def test_the_vehicle_wrapper_and_the_speed_meter():
    with truck_sim_vehicle(seed=5, scenario="pedestrian") as vehicle:
        ob = vehicle.start_episode()
        assert vehicle.commands == TRUCK_COMMAND_NAMES and ob.command == TRUCK_PEDESTRIAN
        assert vehicle.episode == 5 and vehicle.scenario == "truck-track-0" and len(vehicle.road_lines()) == 3
        vehicle.send_action([0.0, 1.0])
        assert vehicle.get_observation().features.step == 1
    rate = measure_steps_per_second(TruckSimSettings(scenario="cross", seed=1), steps=60)
    print(f"truck sim: {rate['steps_per_second']:.0f} steps/s, render {rate['render_ms']:.1f} ms")
    assert rate["steps_per_second"] > 20 and rate["render_ms"] < 20
