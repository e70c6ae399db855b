"""The danger judgement, the reaction delay and the hold, on synthetic features."""

import dataclasses

import numpy as np
import pytest

from common.driving import Features
from common.oversight import DangerSettings, DelaySettings, OverseerSettings
from services.overseer.danger import judge_danger
from services.overseer.overseer import Overseer

SAFE = Features(
    step=0,
    sim_time=0.0,
    distance=0.0,
    speed=10.0,
    command=0,
    lateral_offset=0.0,
    heading_error=0.0,
    lane_width=4.0,
    corridor_lo=-2.0,
    corridor_hi=2.0,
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
    max_steering=0.785,
    wheelbase_half=2.5,
)
DT = 0.2


def at(step, **changes):
    return dataclasses.replace(SAFE, step=step, sim_time=step * DT, **changes)


def test_danger_judgement():
    s = DangerSettings()
    assert judge_danger(SAFE, s, DT) is None
    assert judge_danger(at(0, ttc=1.9), s, DT) == "collision"
    assert judge_danger(at(0, gap=1.0), s, DT) == "collision"
    assert judge_danger(at(0, on_road=False), s, DT) == "departure"
    assert judge_danger(at(0, crashed=True), s, DT) == "collision"
    # heading 0.3 rad at 10 m/s, 3 m/s towards the edge 2 m away: the expert turns it round if
    # it reacts now, not after 3 more steps of the policy (services/overseer/danger.py)
    assert judge_danger(at(0, heading_error=0.3), s, DT, reaction_steps=0) is None
    assert judge_danger(at(0, heading_error=0.3), s, DT, reaction_steps=3) == "departure"


def drive(overseer, vid, dangerous_steps, n=20, episode=0):
    verdicts = []
    for t in range(n):
        f = at(t, ttc=1.0 if t in dangerous_steps else 100.0)  # a car 1 s ahead: danger at any delay
        verdicts.append(overseer.judge(vid, episode, f))
    return verdicts


def test_takeover_starts_exactly_the_delay_after_danger_and_holds():
    o = Overseer(OverseerSettings(delay=DelaySettings(steps=2), hold_s=0.6, policy_hz=5))
    v = drive(o, "car", dangerous_steps={3, 4})
    assert [x.danger for x in v][:6] == [False, False, False, True, True, False]
    # danger first at 3, delay 2 -> takeover 5; danger ended at 4, safe 5, 6, 7 (hold 3 steps) -> back at 7
    assert [t for t, x in enumerate(v) if x.takeover] == [5, 6]
    assert all(x.action is not None and x.action.shape == (2,) for x in v if x.takeover)
    assert all(x.action is None for x in v if not x.takeover)


def test_zero_delay_takes_over_at_the_dangerous_step():
    o = Overseer(OverseerSettings(danger=DangerSettings(confirm_steps=1), delay=DelaySettings(seconds=0.0), hold_s=0.2, policy_hz=5))
    v = drive(o, "car", dangerous_steps={3})
    assert [t for t, x in enumerate(v) if x.takeover] == [3]


def test_a_one_step_glitch_is_ignored_and_confirmation_does_not_add_to_the_delay():
    settings = OverseerSettings(danger=DangerSettings(confirm_steps=2), delay=DelaySettings(steps=3), hold_s=0.2, policy_hz=5)
    assert not any(x.takeover for x in drive(Overseer(settings), "car", dangerous_steps={3, 9}))
    v = drive(Overseer(settings), "car", dangerous_steps={3, 4})
    assert [t for t, x in enumerate(v) if x.takeover] == [6]  # first danger 3 + delay 3
    v = drive(Overseer(dataclasses.replace(settings, delay=DelaySettings(steps=0))), "car", dangerous_steps={3, 4})
    assert [t for t, x in enumerate(v) if x.takeover] == [4]  # confirmed at 4: no earlier


def test_seconds_delay_rounds_to_steps_and_jitter_is_seeded():
    rng = np.random.default_rng(0)
    assert DelaySettings(seconds=0.5).sample_steps(rng, 0.2) == 3  # 2.5 steps: halves round up
    assert DelaySettings(seconds=1.5).sample_steps(rng, 0.2) == 8
    assert DelaySettings(seconds=0.45).sample_steps(rng, 0.2) == 2
    assert DelaySettings(steps=4).sample_steps(rng, 0.2) == 4

    def draws(seed):
        return DelaySettings(seconds=0.5, jitter=0.5).sample_steps(np.random.default_rng(seed), 0.05)

    assert draws(1) == draws(1)
    many = [DelaySettings(seconds=0.5, jitter=0.5).sample_steps(np.random.default_rng(s), 0.05) for s in range(400)]
    assert np.median(many) == pytest.approx(10, abs=1)  # median 0.5 s = 10 steps of 0.05 s
    assert min(many) < 7 and max(many) > 14


def test_each_vehicle_is_judged_as_if_alone():
    settings = OverseerSettings(delay=DelaySettings(seconds=0.6, jitter=0.8), hold_s=0.4, seed=7)
    dangers = {"a": {2, 3, 9, 15}, "b": {1, 6, 7, 12}}
    alone = {vid: drive(Overseer(settings), vid, d) for vid, d in dangers.items()}
    together = Overseer(settings)
    mixed = {"a": [], "b": []}
    for t in range(20):
        for vid in ("b", "a"):
            f = at(t, ttc=1.0 if t in dangers[vid] else 100.0)
            mixed[vid].append(together.judge(vid, 0, f))
    for vid in dangers:
        assert [x.takeover for x in mixed[vid]] == [x.takeover for x in alone[vid]]


def test_new_episode_forgets_pending_takeover_and_steps_must_advance():
    o = Overseer(OverseerSettings(delay=DelaySettings(steps=3), policy_hz=5))
    drive(o, "car", dangerous_steps={18}, n=19)  # takeover pending at 21
    v = drive(o, "car", dangerous_steps=set(), n=5, episode=1)
    assert not any(x.takeover for x in v)
    with pytest.raises(ValueError, match="judged after"):
        o.judge("car", 1, at(2))
