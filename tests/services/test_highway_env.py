"""The driving world over real highway-env episodes."""

import numpy as np
import pytest

from common.driving import COMMAND_FOLLOW, SIDE_MAX_M, ActionError
from services.actor.highway import SIDE_LOOKAHEAD_S, DrivingEnv, WorldSettings, closest_approach
from services.overseer.expert import Expert


@pytest.fixture(scope="module")
def racetrack():
    env = DrivingEnv(WorldSettings(scenario="racetrack", seed=1))
    yield env
    env.close()


def test_observation_is_camera_speed_and_command_only(racetrack):
    obs, info = racetrack.reset()
    assert set(obs) == {"frames", "speed", "command"}
    assert obs["frames"].shape == (4, 84, 84) and obs["frames"].dtype == np.uint8
    assert obs["frames"].std() > 5  # a real picture, not a blank
    assert obs["speed"] == pytest.approx(10.0) and obs["command"] == COMMAND_FOLLOW
    assert info["features"].step == 0 and info["features"].on_road


def test_frame_stack_shifts_by_one_frame_per_step(racetrack):
    obs, _ = racetrack.reset()
    assert all(np.array_equal(obs["frames"][0], obs["frames"][i]) for i in range(4))  # padded with the first frame
    for _ in range(5):
        nxt, *_ = racetrack.step(np.array([0.1, 0.0]))
        np.testing.assert_array_equal(nxt["frames"][:-1], obs["frames"][1:])
        obs = nxt


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [1.5, 0.0], [0.0, 0.5], [0.0, -1.0], [0.1], [[0.0, 0.0]]])
def test_illegal_actions_are_refused_before_the_simulator(racetrack, bad):
    racetrack.reset()
    before = racetrack.ego_position
    with pytest.raises(ActionError):
        racetrack.step(bad)
    assert racetrack.ego_position == before


def test_speed_controller_holds_target_and_brake_stops_without_reversing(racetrack):
    racetrack.reset()
    expert = Expert()
    obs, _, _, _, info = racetrack.step(np.zeros(2, np.float32))
    for _ in range(20):
        a = expert.act(info["features"])
        obs, _, _, _, info = racetrack.step(np.array([a[0], 1.0]))
    assert info["features"].speed == pytest.approx(0.0, abs=1e-6)
    stopped_at = info["features"].distance
    for _ in range(5):
        obs, _, _, _, info = racetrack.step(np.array([0.0, 1.0]))
    assert info["features"].speed >= -1e-9 and info["features"].distance == pytest.approx(stopped_at, abs=1e-6)
    for _ in range(40):
        obs, _, _, _, info = racetrack.step(np.array([expert.act(info["features"])[0], 0.0]))
    assert info["features"].speed == pytest.approx(10.0, abs=0.2)


def test_leaving_the_road_ends_the_episode_with_its_reason(racetrack):
    racetrack.reset()
    for _ in range(100):
        _, _, terminated, truncated, info = racetrack.step(np.array([1.0, 0.0]))
        if terminated:
            break
    assert terminated and not truncated and info["end_reason"] == "departure"
    assert not info["features"].on_road


def test_same_seed_same_frames():
    a, b = (DrivingEnv(WorldSettings(scenario="highway", seed=4)) for _ in range(2))
    oa, _ = a.reset()
    ob, _ = b.reset()
    for _ in range(10):
        oa, *_ = a.step(np.array([0.05, 0.0]))
        ob, *_ = b.step(np.array([0.05, 0.0]))
    np.testing.assert_array_equal(oa["frames"], ob["frames"])
    a.close(), b.close()


def test_highway_planner_issues_both_lane_changes_and_the_corridor_covers_them():
    env = DrivingEnv(WorldSettings(scenario="highway", seed=3, episode_seconds=200))
    expert = Expert()
    _, info = env.reset()
    seen = {0: 0, 1: 0, 2: 0}
    for _ in range(600):
        f = info["features"]
        if f.command == 1:  # changing left: the lane being left lies to the right
            assert f.corridor_hi == pytest.approx(f.corridor_lo + 2 * f.lane_width)
        _, _, terminated, truncated, info = env.step(expert.act(f))
        seen[info["features"].command] += 1
        if terminated or truncated:
            break
    env.close()
    assert all(n > 0 for n in seen.values()), seen


def test_the_planner_counts_the_lane_changes_completed_and_abandoned():
    # commands every 2-3 s after the last, abandoned after 5 s: the expert completes them (in ~3.5 s), a car held
    # straight abandons them
    world = WorldSettings(scenario="highway", seed=3, traffic=0, lane_change_every_s=(2.0, 3.0), lane_change_timeout_s=5.0)
    env = DrivingEnv(world)
    counts = {}
    for driver in ("expert", "straight"):
        _, info = env.reset(seed=3)
        assert env.lane_changes == {"commanded": 0, "completed": 0, "abandoned": 0}
        for _ in range(150):  # 30 s
            action = Expert().act(info["features"]) if driver == "expert" else np.zeros(2)
            _, _, terminated, truncated, info = env.step(action)
            assert not (terminated or truncated)
        counts[driver] = env.lane_changes
    env.close()
    expert, straight = counts["expert"], counts["straight"]
    assert expert["completed"] >= 3 and expert["abandoned"] == 0 and expert["commanded"] - expert["completed"] <= 1
    assert straight["commanded"] >= 3 and straight["completed"] == 0 and straight["commanded"] - straight["abandoned"] <= 1


def test_unknown_scenario_and_dummy_video_driver_are_clear_errors(monkeypatch):
    with pytest.raises(ValueError, match="unknown scenario"):
        WorldSettings(scenario="moon").resolved()
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    with pytest.raises(RuntimeError, match="all zeros"):
        DrivingEnv(WorldSettings())


def test_closest_approach_over_the_look_ahead():
    assert closest_approach(-20.0, 20.0, 1.5) == 0.0  # 20 m behind, 20 m/s faster: level within 1 s
    assert closest_approach(-20.0, 10.0, 1.5) == pytest.approx(5.0)  # 10 m/s faster: 5 m behind after 1.5 s
    assert closest_approach(-20.0, 5.0, 1.5) == pytest.approx(12.5)  # still 12.5 m behind after 1.5 s
    assert closest_approach(-20.0, -5.0, 1.5) == 20.0  # falling back
    assert closest_approach(15.0, -4.0, 1.5) == pytest.approx(9.0)  # ahead, the ego closing in
    assert closest_approach(3.0, 0.0, 1.5) == 3.0


def test_a_car_closing_in_from_behind_in_the_next_lane_counts_as_alongside():
    env = DrivingEnv(WorldSettings(scenario="highway", seed=3, traffic=1))
    env.reset()
    road = env._env.unwrapped.road
    ego = env._ego
    other = next(v for v in road.vehicles if v is not ego)
    _from, _to, lane_id = ego.lane_index
    beside = (_from, _to, lane_id + 1 if lane_id + 1 < len(road.network.graph[_from][_to]) else lane_id - 1)
    lane = road.network.get_lane(beside)
    s_ego = lane.local_coordinates(ego.position)[0]
    other.position = lane.position(s_ego - 20.0, 0.0)
    other.heading = lane.heading_at(s_ego - 20.0)
    other.lane_index, other.lane = beside, lane
    try:
        other.speed = ego.speed  # 20 m behind at the same speed: not alongside
        assert max(env._side_clearance(SIDE_LOOKAHEAD_S)) == SIDE_MAX_M
        other.speed = ego.speed + 10.0  # closing at 10 m/s: 5 m behind within 1.5 s
        gap = min(env._side_clearance(SIDE_LOOKAHEAD_S))
        assert 0.0 < gap < lane.width_at(s_ego)
        assert min(env._side_clearance(0.0)) == SIDE_MAX_M  # not alongside now
    finally:
        env.close()


def test_a_machine_without_a_screen_renders_offscreen_without_sdls_wayland_error():
    """SDL probes Wayland first and prints 'error: XDG_RUNTIME_DIR is invalid' on a headless
    Linux machine, into the terminal of `deploy/up.sh`; the world opens the offscreen driver itself."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER", "XDG_RUNTIME_DIR")}
    script = (
        "import os; from services.actor.highway import DrivingEnv; e = DrivingEnv(); obs, _ = e.reset(seed=3); "
        "print(round(float(obs['frames'].std()), 1), os.environ.get('SDL_VIDEODRIVER'))"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120, check=True)
    std, driver = done.stdout.split()
    assert float(std) > 5 and driver == "None"  # a real picture; the variable is not left set for the overseer's has_display
    assert "XDG_RUNTIME_DIR" not in done.stderr


def test_a_screen_or_a_chosen_driver_is_left_to_sdl():
    from services.actor.highway import open_headless_display

    for env in ({"DISPLAY": ":0"}, {"WAYLAND_DISPLAY": "wayland-0"}, {"SDL_VIDEODRIVER": "x11"}):
        before = dict(env)
        open_headless_display(env)
        assert env == before
