"""The expert π* drives each scenario for 10 simulated minutes with no crash and no departure."""

import pytest

from services.actor.highway import DrivingEnv, WorldSettings
from services.overseer.expert import Expert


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
