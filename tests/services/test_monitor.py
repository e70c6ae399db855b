"""The monitor: real Zenoh on loopback in, a real .rrd out, read back with Rerun's own reader.

A test session publishes states (known x, y) for two actors, verdicts with one
takeover, learner metrics and a liveliness token; the monitor service runs in a thread
until a stop event; then `RrdReader(path).store()` must hold the entities with exactly
what was published. A flood into a tiny inbox must be counted as drops while the
monitor keeps going. The pure parts (inbox, metric paths, viewer checks) are tested
without the bus.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from collections import defaultdict

import numpy as np
import pytest
import zenoh
from rerun.chunk import RrdReader

from common import keys
from common.bus import declare_alive, open_session, put_reliable
from common.codec import encode_metrics, encode_state, encode_verdict
from common.driving import Features, Verdict
from services.monitor.blueprint import learner_metric_path, service_metric_path
from services.monitor.inbox import Inbox
from services.monitor.monitor import EXPERT_COLOR, POLICY_COLOR, MonitorSettings
from services.monitor.service import MonitorService
from services.monitor.viewer import ViewerError, ViewerSettings, has_display, open_recording
from zenoh_helpers import RouterThread, wait_until

RUN = "mon-test"
N = 40
TAKEOVER = range(10, 16)  # the overseer drives steps 10..15; step 16 is handed back

BASE = Features(
    step=0, sim_time=0.0, distance=0.0, speed=20.0, command=0, lateral_offset=0.0, heading_error=0.0,
    lane_width=4.0, corridor_lo=-2.0, corridor_hi=2.0, curvature=0.0, gap=200.0, ttc=100.0,
    clear_left=10.0, clear_right=10.0, on_road=True, crashed=False, x=0.0, y=0.0, heading=0.0,
    yaw_rate=0.0, target_speed=20.0, max_steering=0.25, wheelbase_half=2.5,
)  # fmt: skip


def xy(actor: str, step: int) -> tuple[float, float]:
    """Known, distinct positions per actor and step (float32-exact)."""
    return (4.0 * step + (0.5 if actor == "b" else 0.0), 2.0 + (4.0 if actor == "b" else 0.0) + 0.25 * (step % 3))


def state(actor: str, step: int, **changes) -> bytes:
    x, y = xy(actor, step)
    f = dataclasses.replace(BASE, step=step, sim_time=0.2 * step, distance=4.0 * step, x=x, y=y, **changes)
    driver = 1 if actor == "a" and (step - 1) in TAKEOVER else 0  # who drove the previous step
    extra = {"subgoal_distance": 0.5 + 0.01 * step} if actor == "a" else {}
    return encode_state(actor, 0, f, extra, policy_version=3, driver=driver)


def verdict(actor: str, step: int) -> bytes:
    on = actor == "a" and step in TAKEOVER
    return encode_verdict(actor, Verdict(0, step, on, on, np.array([0.1, 0.0], np.float32) if on else None))


def read_rrd(path) -> dict[str, list[dict]]:
    """entity path (no leading /) -> rows (column name -> value), over all chunks."""
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in RrdReader(path).store().stream():
        d = chunk.to_record_batch().to_pydict()
        names = [n for n in d if n != "rerun.controls.RowId"]
        for i in range(chunk.num_rows):
            rows[chunk.entity_path.lstrip("/")].append({n: d[n][i] for n in names})
    return rows


def by_step(rows: list[dict], column: str) -> list[tuple[int, object]]:
    return sorted((r["step"], r[column]) for r in rows if r.get(column) is not None)


def scalars(rows: list[dict]) -> list[float]:
    return [r["Scalars:scalars"][0] for r in rows if r.get("Scalars:scalars") is not None]


@pytest.fixture(scope="module")
def router():
    with RouterThread() as r:
        yield r


class Running:
    """A MonitorService in a thread with its own session, stopped on leaving the block."""

    def __init__(self, router, tmp_path, settings: MonitorSettings | None = None):
        self.router, self.tmp_path, self.settings = router, tmp_path, settings
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self.service: MonitorService | None = None

    def _run(self):
        try:
            with open_session(self.router.client_options()) as session:
                self.service = MonitorService(session, RUN, runs_dir=self.tmp_path, settings=self.settings)
                self.ready.set()
                self.service.run(self.stop)
        except Exception as e:
            self.error = e
            self.ready.set()

    def __enter__(self):
        self.thread = threading.Thread(target=self._run, name="monitor", daemon=True)
        self.thread.start()
        assert self.ready.wait(10) and self.error is None, self.error
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(15)
        assert not self.thread.is_alive(), "the monitor did not stop"
        assert self.error is None, self.error


def test_a_run_is_recorded_with_the_published_values(router, tmp_path):
    metrics = {"losses/loss": 0.7, "losses/d_plus": 0.3, "losses/d_minus": 1.2, "learner/version": 3, "data/frames": 500, "lag/mean": 0.5, "note": "text"}
    with Running(router, tmp_path) as mon, open_session(router.client_options()) as pub:
        token = declare_alive(pub, RUN, "actor", "a")
        token_b = declare_alive(pub, RUN, "actor", "b")
        assert wait_until(lambda: all(mon.service.roster.is_alive(a) for a in ("a", "b")), timeout=5)  # only actors on the bus are drawn
        for step in range(N):
            for actor in ("a", "b"):
                put_reliable(pub, keys.actor_state(RUN, actor), state(actor, step))
                put_reliable(pub, keys.overseer_command(RUN, actor), verdict(actor, step))
        put_reliable(pub, keys.metrics(RUN, "learner", "main"), encode_metrics("learner", "main", metrics))
        put_reliable(pub, keys.metrics(RUN, "overseer", "sim"), encode_metrics("overseer", "sim", {"overseer/states": 80}))
        # a state of "b" on a's key: refused, not drawn
        put_reliable(pub, keys.actor_state(RUN, "a"), state("b", 99))
        assert wait_until(lambda: mon.service.received >= 4 * N + 3, timeout=10), mon.service.received
        assert wait_until(lambda: mon.service.monitor.counters.metrics == 2, timeout=5)
        assert wait_until(lambda: mon.service.monitor.services.get(("actor", "a")) is True, timeout=5)
        token.undeclare()
        assert wait_until(lambda: mon.service.monitor.services.get(("actor", "a")) is False, timeout=5)
        assert wait_until(lambda: "a" not in mon.service.monitor.actors, timeout=5)  # its token went: forgotten, after writing it out
        svc = mon.service
        token_b.undeclare()
    assert svc.monitor.counters.refused == 1
    rows = read_rrd(tmp_path / RUN / "monitor.rrd")

    reader = RrdReader(tmp_path / RUN / "monitor.rrd")
    (entry,) = reader.recordings()
    assert (entry.application_id, entry.recording_id) == ("lfi", RUN)
    assert reader.blueprints(), "a default blueprint travels with the recording"

    for actor in ("a", "b"):
        for what in ("trajectory", "path", "position"):
            assert f"map/actors/{actor}/{what}" in rows
        for what in ("speed", "policy_version", "takeover", "danger"):
            assert f"actors/{actor}/{what}" in rows
        traj = by_step(rows[f"map/actors/{actor}/trajectory"], "Points2D:positions")
        assert [s for s, _ in traj] == list(range(N))
        assert [tuple(p[0]) for _, p in traj] == [xy(actor, s) for s in range(N)]
        assert [v[0] for _, v in by_step(rows[f"actors/{actor}/speed"], "Scalars:scalars")] == [20.0] * N
        assert set(scalars(rows[f"actors/{actor}/policy_version"])) == {3.0}

    # colours: the state after each expert step is orange, every other point blue
    colors = dict(by_step(rows["map/actors/a/trajectory"], "Points2D:colors"))
    assert [s for s, c in colors.items() if c[0] == EXPERT_COLOR] == [s + 1 for s in TAKEOVER]
    assert all(c[0] == POLICY_COLOR for _, c in by_step(rows["map/actors/b/trajectory"], "Points2D:colors"))

    # takeover marks exactly where the verdicts turned on (10) and off again (16), at those states' positions
    marks = by_step(rows["map/actors/a/takeovers"], "Points2D:labels")
    assert marks == [(10, ["takeover"]), (16, ["hand-back"])]
    pos = dict(by_step(rows["map/actors/a/takeovers"], "Points2D:positions"))
    assert [tuple(p[0]) for p in pos.values()] == [xy("a", 10), xy("a", 16)]
    assert "map/actors/b/takeovers" not in rows
    flags = by_step(rows["actors/a/takeover"], "Scalars:scalars")
    assert [s for s, v in flags if v[0] == 1.0] == list(TAKEOVER) and len(flags) == N
    assert all(v[0] == 0.0 for _, v in by_step(rows["actors/b/takeover"], "Scalars:scalars"))

    # sub-goal distances where the states carried them, and only there
    sub = by_step(rows["actors/a/subgoal_distance"], "Scalars:scalars")
    assert [s for s, _ in sub] == list(range(N))
    assert all(math.isfinite(v[0]) and v[0] == pytest.approx(0.5 + 0.01 * s) for s, v in sub)
    assert "actors/b/subgoal_distance" not in rows
    assert "map/actors/a/failures" not in rows

    assert scalars(rows["learner/losses/loss"]) == [pytest.approx(0.7)]
    assert scalars(rows["learner/d_plus"]) == [pytest.approx(0.3)]
    assert scalars(rows["learner/d_minus"]) == [pytest.approx(1.2)]
    assert scalars(rows["learner/version"]) == [3.0]
    assert scalars(rows["learner/lag/mean"]) == [0.5]
    assert scalars(rows["learner/data/frames"]) == [500.0]
    assert scalars(rows["metrics/overseer/sim/states"]) == [80.0]
    assert all("wall_time" in r for r in rows["learner/version"])

    assert scalars(rows["services/actor/a/alive"]) == [1.0, 0.0]
    assert 1.0 in scalars(rows["services/monitor/main/alive"])
    dropped = scalars(rows["monitor/dropped"])
    assert dropped and set(dropped) == {0.0}


def test_a_flood_into_a_tiny_inbox_is_counted_and_the_monitor_goes_on(router, tmp_path):
    settings = MonitorSettings(queue_size=2)
    with Running(router, tmp_path, settings) as mon, open_session(router.client_options()) as pub:
        tokens = [declare_alive(pub, RUN, "actor", a) for a in ("a", "late")]
        assert wait_until(lambda: all(mon.service.roster.is_alive(a) for a in ("a", "late")), timeout=5)
        payloads = [state("a", s % 1000) for s in range(3000)]
        key = keys.actor_state(RUN, "a")
        for p in payloads:
            pub.put(key, p, congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_until(lambda: mon.service.inbox.offered >= 3000, timeout=10), mon.service.inbox.offered
        assert mon.service.inbox.dropped > 0
        # afterwards, it still draws what comes
        put_reliable(pub, keys.actor_state(RUN, "late"), state("late", 7))
        assert wait_until(lambda: "late" in mon.service.monitor.actors, timeout=5)
        dropped = mon.service.inbox.dropped
        for token in tokens:
            token.undeclare()
    assert dropped + mon.service.received == mon.service.inbox.offered
    rows = read_rrd(tmp_path / RUN / "monitor.rrd")
    assert [tuple(p[0]) for _, p in by_step(rows["map/actors/late/trajectory"], "Points2D:positions")] == [xy("late", 7)]
    assert max(scalars(rows["monitor/dropped"])) == dropped > 0


def test_only_actors_on_the_bus_are_drawn_at_most_max_actors_and_a_gone_one_is_forgotten(router, tmp_path):
    from common.roster import RosterSettings

    settings = MonitorSettings(roster=RosterSettings(max_actors=3))
    with Running(router, tmp_path, settings) as mon, open_session(router.client_options()) as pub:
        # r3 comes once the first three are on the roster: tokens declared together may reach a monitor that is
        # still subscribing through its liveliness query, whose replies come in no particular order.
        tokens = {a: declare_alive(pub, RUN, "actor", a) for a in ("r0", "r1", "r2")}
        assert wait_until(lambda: all(mon.service.roster.is_alive(a) for a in tokens), timeout=5)
        tokens["r3"] = declare_alive(pub, RUN, "actor", "r3")
        time.sleep(0.5)
        assert not mon.service.roster.is_alive("r3")  # no room
        for step in range(5):
            for actor in [*tokens, *(f"forged-{i}" for i in range(200))]:
                put_reliable(pub, keys.actor_state(RUN, actor), state(actor, step))
        assert wait_until(lambda: mon.service.received >= 5 * 204, timeout=20), mon.service.received
        drawn = set(mon.service.monitor.actors)
        tokens["r0"].undeclare()
        assert wait_until(lambda: "r0" not in mon.service.monitor.actors, timeout=5)
        assert wait_until(lambda: mon.service.roster.is_alive("r3"), timeout=5)  # the room r0 left goes to r3, waiting on the bus
        put_reliable(pub, keys.actor_state(RUN, "r3"), state("r3", 7))
        assert wait_until(lambda: "r3" in mon.service.monitor.actors, timeout=5)
        c = mon.service.monitor.counters
        for token in list(tokens.values())[1:]:
            token.undeclare()
    assert drawn == {"r0", "r1", "r2"}  # the three that were first on the bus; r3 found no room
    assert c.states == 16 and c.unconfirmed == 5 * 201
    rows = read_rrd(tmp_path / RUN / "monitor.rrd")
    assert not any(path.startswith(("map/actors/forged", "actors/forged")) for path in rows)
    assert [s for s, _ in by_step(rows["map/actors/r3/trajectory"], "Points2D:positions")] == [7]
    assert [s for s, _ in by_step(rows["map/actors/r0/trajectory"], "Points2D:positions")] == list(range(5))


def test_inbox_drops_the_oldest_and_counts():
    inbox = Inbox(3)
    assert [inbox.offer(i) for i in range(5)] == [True, True, True, False, False]
    assert (inbox.dropped, inbox.offered, len(inbox)) == (2, 5, 3)
    assert inbox.drain(timeout=0) == [2, 3, 4]
    assert inbox.drain(timeout=0.01) == []


def test_metric_names_become_entity_paths():
    assert learner_metric_path("losses/loss") == "learner/losses/loss"
    assert learner_metric_path("losses/triplet") == "learner/losses/triplet"
    assert learner_metric_path("losses/d_plus") == "learner/d_plus"
    assert learner_metric_path("losses/d_minus") == "learner/d_minus"
    assert learner_metric_path("learner/version") == "learner/version"
    assert learner_metric_path("lag/mean") == "learner/lag/mean"
    assert learner_metric_path("data/frames") == "learner/data/frames"
    assert learner_metric_path("losses/samples_per_s") == "learner/perf/samples_per_s"
    assert service_metric_path("overseer", "sim", "overseer/takeover_verdicts") == "metrics/overseer/sim/takeover_verdicts"
    assert service_metric_path("actor", "car:0", "odd name") == "metrics/actor/car\\:0/odd\\ name"


@pytest.mark.skipif(sys.platform in ("darwin", "win32"), reason="a native window can always open there")
def test_viewer_settings_and_spawn_without_a_display(tmp_path, monkeypatch):
    with pytest.raises(ValueError):
        ViewerSettings("window")
    with pytest.raises(ValueError):
        ViewerSettings("connect")
    assert not has_display({})
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert not has_display()
    with pytest.raises(ViewerError, match="no display"):
        open_recording("r", tmp_path / "r" / "monitor.rrd", ViewerSettings("spawn"))


def test_markers_wait_for_their_state_and_failures_are_marked(tmp_path):
    from common.codec import decode_state, decode_verdict
    from services.monitor.monitor import Monitor

    path = tmp_path / "pure" / "monitor.rrd"
    recording = open_recording("pure", path)
    monitor = Monitor(recording.stream, MonitorSettings(verdict_wait_s=1.0))
    for step in range(9, 13):
        # the verdict arrives before its state (two subscriptions, no order between them)
        monitor.on_verdict(*decode_verdict(verdict("a", step)), wall=100.0 + step)
        if step != 11:  # the state of step 11 is lost
            monitor.on_state(decode_state(state("a", step, crashed=step == 12)), wall=100.0 + step)
        monitor.flush(100.0 + step)
    monitor.on_verdict(*decode_verdict(verdict("a", 16)), wall=116.0)  # hand-back, its state never comes
    monitor.close(117.0)
    recording.close()
    rows = read_rrd(path)
    assert by_step(rows["map/actors/a/takeovers"], "Points2D:labels") == [(10, ["takeover"])]
    assert monitor.counters.markers_lost == 1
    # step 11 still has its takeover flag, on the step and wall clocks only
    flags = {r["step"]: (r["Scalars:scalars"][0], r.get("sim_time") is not None) for r in rows["actors/a/takeover"] if r.get("Scalars:scalars")}
    assert flags == {9: (0.0, True), 10: (1.0, True), 11: (1.0, False), 12: (1.0, True), 16: (0.0, False)}
    assert by_step(rows["map/actors/a/failures"], "Points2D:labels") == [(12, ["crash"])]
    # the path joins the states that came: 9->10, then 10->12 over the lost one
    assert [s for s, _ in by_step(rows["map/actors/a/path"], "LineStrips2D:strips")] == [10, 12]


def test_cameras_the_road_segment_summaries_and_iteration_metrics_are_recorded(router, tmp_path):
    from common.codec import CameraMessage, RoadMessage, SummaryMessage, encode_camera, encode_road, encode_summary

    lines = (np.array([[0, 0], [10, 0]], np.float32), np.array([[0, 4], [5, 4], [10, 5]], np.float32))
    road = encode_road(RoadMessage("a", "track", lines))
    frames = [np.full((84, 84), 40 * (i + 1), np.uint8) for i in range(3)]
    summaries = [SummaryMessage(f"a-0-{i}", "a", 0, "lbb", 10 * i, 10 * i + 9, 8 + i, 3, 5, 2, 100 + 8 * (i + 1)) for i in range(2)]
    with open_session(router.client_options()) as pub:
        # The actor's road is there before the monitor starts: the monitor must ask for it.
        queryable = pub.declare_queryable(keys.actor_road(RUN, "a"), lambda q: q.reply(keys.actor_road(RUN, "a"), road))
        token = declare_alive(pub, RUN, "actor", "a")
        with Running(router, tmp_path) as mon:
            assert wait_until(lambda: mon.service.monitor.counters.roads == 1 and mon.service.roster.is_alive("a"), timeout=10)
            put_reliable(pub, keys.actor_road(RUN, "b"), encode_road(RoadMessage("b", "track", lines[:1])))  # same scenario: drawn once
            for i, frame in enumerate(frames):
                cam = CameraMessage("a", 0, 5 * i, i * 1.0, 0, "follow", i % 2, frame)
                put_reliable(pub, keys.actor_camera(RUN, "a"), encode_camera(cam))
            put_reliable(pub, keys.actor_camera(RUN, "b"), encode_camera(dataclasses.replace(cam, actor_id="a")))  # wrong key: refused
            for s in summaries:
                put_reliable(pub, keys.learner_segments(RUN), encode_summary(s))
            line = {"iteration": 2, "iteration/distance_without_intervention": 123.5, "iteration/takeovers": 7, "iteration/losses/loss": 0.25}
            put_reliable(pub, keys.metrics(RUN, "learner", "main"), encode_metrics("learner", "main", line))
            c = mon.service.monitor.counters
            assert wait_until(lambda: (c.cameras, c.summaries, c.metrics, c.refused) == (3, 2, 1, 1), timeout=10), c
            assert wait_until(lambda: mon.service.received >= 8, timeout=5)
        queryable.undeclare()
        token.undeclare()
    assert c.roads == 1
    rows = read_rrd(tmp_path / RUN / "monitor.rrd")
    strips = [r["LineStrips2D:strips"] for r in rows["map/road/track"] if r.get("LineStrips2D:strips") is not None]
    assert len(strips) == 1 and [np.asarray(s).tolist() for s in strips[0]] == [line.tolist() for line in lines]
    images = [r for r in rows["cameras/a"] if r.get("Image:buffer") is not None]
    assert [r["step"] for r in images] == [0, 5, 10]
    assert [set(np.asarray(r["Image:buffer"][0]).tolist()) for r in images] == [{40}, {80}, {120}]
    boxes = by_step(rows["cameras/a/driver"], "Boxes2D:labels")
    assert boxes == [(0, ["follow · policy"]), (5, ["follow · expert"]), (10, ["follow · policy"])]
    colors = [c[0] for _, c in by_step(rows["cameras/a/driver"], "Boxes2D:colors")]
    assert colors == [POLICY_COLOR, EXPERT_COLOR, POLICY_COLOR]
    assert "cameras/b" not in rows
    assert scalars(rows["learner/data/frames"]) == [108.0, 116.0]
    assert scalars(rows["actors/a/frames_stored"]) == [8.0, 17.0]
    texts = [r["TextLog:text"] for r in rows["learner/segments"] if r.get("TextLog:text") is not None]
    assert texts[0] == ["a-0-0: 8 labelled (3 expert, 5 backtracked), lbb, steps 0-9, version 2"] and len(texts) == 2
    assert scalars(rows["learner/iteration/distance_without_intervention"]) == [123.5]
    assert scalars(rows["learner/iteration/takeovers"]) == [7.0]
    assert scalars(rows["learner/iteration/losses/loss"]) == [0.25]
    assert all(r.get("iteration") == 2 for r in rows["learner/iteration/takeovers"])
