"""The actor's real-time clock: a fixed control rate, the latest verdict wins, the loop
never waits for the overseer after an episode's first step, and a silent overseer stops
the vehicle. A real highway-env vehicle paced by the wall clock; the overseer link is a
scripted stand-in whose verdicts arrive a set number of steps late."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common.collection import BacktrackSettings
from common.driving import Verdict
from services.actor.actor import Actor, RealTimeClock
from services.actor.backtracker import Backtracker
from services.actor.highway import DrivingEnv, WorldSettings
from services.actor.policies import ZeroPolicy
from services.actor.vehicle import GymVehicle

EXPERT = np.array([0.02, 0.0], np.float32)


class LateLink:
    """Verdicts that arrive `lag` steps after their state; takeover on the steps in `takeover`."""

    def __init__(self, lag: int, takeover=(), silent_after: int | None = None):
        self.lag, self.takeover, self.silent_after = lag, set(takeover), silent_after
        self.sent: list[int] = []
        self.received_calls = 0

    def send(self, episode, features, demonstrate=False):
        self.sent.append(features.step)
        self.episode = episode

    def _verdict(self, step):
        on = step in self.takeover
        return Verdict(self.episode, step, on, on, EXPERT if on else None)

    def receive(self, episode, step):
        self.received_calls += 1
        return self._verdict(step)

    def latest(self, episode):
        # step 0's verdict came with the handshake; later ones trail their states by `lag`
        return self._verdict(max(self.sent[-1] - self.lag, 0))

    def silent_s(self):
        return 10.0 if self.silent_after is not None and self.sent[-1] >= self.silent_after else 0.0


class Recorder(GymVehicle):
    """A real-time GymVehicle that remembers what it was told to do."""

    def __init__(self, hz: float):
        super().__init__(DrivingEnv(WorldSettings(scenario="highway", traffic=0, seed=3)), ("follow", "left", "right"), hz, realtime=True)
        self.actions: list[np.ndarray] = []
        self.stops = 0
        self.times: list[float] = []

    def send_action(self, action):
        self.times.append(time.monotonic())
        self.actions.append(np.asarray(action).copy())
        return super().send_action(action)

    def stop(self):
        self.stops += 1


def test_clock_keeps_its_rate_and_skips_ticks_it_overran():
    now = [0.0]
    slept = []

    def sleep(s):
        slept.append(round(s, 9))
        now[0] += s

    clock = RealTimeClock(10.0, now=lambda: now[0], sleep=sleep)
    now[0] += 0.03  # a 30 ms step
    clock.wait()
    assert slept == [0.07] and now[0] == 0.1
    now[0] += 0.25  # a 250 ms step overruns ticks 0.2 and 0.3
    clock.wait()
    assert clock.overruns == 2 and slept[-1] == 0.05 and round(now[0], 9) == 0.4
    clock.wait()
    assert round(now[0], 9) == 0.5


def test_the_latest_verdict_wins_and_the_loop_never_waits():
    vehicle = Recorder(hz=50.0)
    link = LateLink(lag=2, takeover=range(10, 15))
    kept = []
    actor = Actor("rt", vehicle, ZeroPolicy(), link, [Backtracker(BacktrackSettings(mode="col", k=0), kept.append, "rt")])
    try:
        actor.run(seconds=30 * 0.2)  # 30 steps of 0.2 s on an empty straight highway
    finally:
        vehicle.disconnect()
    assert link.received_calls == 1  # only the first step waited (the handshake)
    assert len(vehicle.actions) == 30
    # verdict for step s arrives at step s + 2: the expert's action is executed on steps 12..16
    expert_steps = [i for i, a in enumerate(vehicle.actions) if np.array_equal(a, EXPERT)]
    assert expert_steps == list(range(12, 17))
    # the col segment holds exactly the steps the expert drove, labelled with its action
    (segment,) = kept
    labelled = segment.steps[segment.labelled].tolist()
    assert labelled == list(range(12, 17)) and np.allclose(segment.label[segment.labelled], EXPERT)
    # 50 Hz: step i never before its tick at i x 20 ms (a late step is followed by a shorter
    # interval back onto the schedule), and the 29 intervals average 20 ms
    since = np.asarray(vehicle.times) - vehicle.times[0]
    assert (since >= np.arange(30) * 0.02 - 0.002).all()
    assert abs(np.diff(vehicle.times).mean() - 0.02) < 0.004


def test_a_silent_overseer_stops_the_vehicle_and_ends_the_episode():
    vehicle = Recorder(hz=50.0)
    link = LateLink(lag=0, silent_after=8)
    actor = Actor("rt", vehicle, ZeroPolicy(), link)
    try:
        driven = actor.run_episode(max_seconds=100.0)
    finally:
        vehicle.disconnect()
    assert actor.last_end_reason == "overseer_silent"
    assert len(vehicle.actions) == 8 and driven == pytest.approx(8 * 0.2)
    assert vehicle.stops >= 1
