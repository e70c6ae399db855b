"""The monitor's pure logic: decoded bus messages in, Rerun log calls out (no Zenoh here).

`Monitor` writes into one Rerun recording of a run (made by `open_recording`,
services/monitor/viewer.py) and turns what the bus carries into entities (their paths
and the layout are in services/monitor/blueprint.py): each vehicle's trajectory on a
2D map coloured by who drove it, its current position, takeover start and hand-back
markers, failures, and per-step scalars (speed, policy version, sub-goal distance,
takeover, danger); the learner's losses, d+ / d−, version and policy lag; each
service's liveliness; and the monitor's own counters (``monitor/dropped``). Per-step
data is buffered and written with `rr.send_columns` at each `Monitor.flush` (hundreds
of rows per call instead of one `log` per value); rare messages are logged at once::

    recording = open_recording("r1", Path("runs/r1/monitor.rrd"), ViewerSettings("none"))
    monitor = Monitor(recording.stream)
    monitor.on_state(decode_state(payload), wall=time.time())
    monitor.flush(time.time())
    monitor.close(time.time()); recording.close()
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass, field
from typing import cast

import numpy as np
import rerun as rr

from common.codec import CameraMessage, MetricsMessage, RoadMessage, ScheduleMessage, StateMessage, SummaryMessage
from common.driving import DRIVER_EXPERT, DRIVER_NAMES, Verdict
from services.monitor.blueprint import (
    GRADIENT_STEP,
    ITERATION,
    SIM_TIME,
    STEP,
    WALL_TIME,
    actor_map_path,
    actor_scalar_path,
    alive_path,
    camera_path,
    default_blueprint,
    learner_metric_path,
    road_path,
    service_metric_path,
)
from services.monitor.settings import MonitorSettings

log = logging.getLogger(__name__)

MAX_ROADS = 64
"""Scenarios whose road is drawn, at most."""

# Colours (RGBA): who drove a step, and the markers.
POLICY_COLOR = 0x1F77B4FF  # blue
EXPERT_COLOR = 0xFF7F0EFF  # orange
TAKEOVER_START_COLOR = 0xD62728FF  # red: the expert takes over
TAKEOVER_END_COLOR = 0x2CA02CFF  # green: control handed back to the policy
FAILURE_COLOR = 0x000000FF  # black: crashed or off the road
ROAD_COLOR = 0x9A9A9AFF  # grey: the painted lines
# Per-actor line colours in the plots: none of the colours above, so that a speed line
# is never mistaken for "the expert drove".
ACTOR_PALETTE = (0x2CA02CFF, 0x9467BDFF, 0x8C564BFF, 0xE377C2FF, 0x17BECFFF, 0xBCBD22FF, 0x7F7F7FFF)


def _ui_points(size: float) -> float:
    """A radius in UI points, as the one number rerun makes of it (its type says any array)."""
    return cast(float, rr.Radius.ui_points(size))


# Radii in UI points (negative = points on screen, not metres): the highway is 1.5 km
# long and 16 m wide, so a radius in metres would vanish or swamp the lanes.
TRAJECTORY_RADIUS = _ui_points(1.5)
PATH_RADIUS = _ui_points(1.0)
POSITION_RADIUS = _ui_points(6.0)
MARKER_RADIUS = _ui_points(5.0)
ROAD_RADIUS = _ui_points(0.75)
CAMERA_BORDER_RADIUS = _ui_points(3.0)


@dataclass
class MonitorCounters:
    states: int = 0
    verdicts: int = 0
    metrics: int = 0
    refused: int = 0
    """Messages that failed decoding or did not match their key (counted by the service)."""
    markers_lost: int = 0
    """Takeover transitions whose state never arrived (dropped), so no position to mark."""
    ignored_values: int = 0
    """Metric values or sub-goal distances that were not numbers."""
    cameras: int = 0
    roads: int = 0
    summaries: int = 0
    repeated: int = 0
    """Verdicts for a step already drawn (heartbeats, answers to a resent state)."""
    unconfirmed: int = 0
    """Messages of an actor id without a liveliness token (or past `max_actors` of them), not drawn (counted by the service)."""


@dataclass
class _Rows:
    """Column buffers of one entity family: the index columns plus named value columns."""

    steps: list = field(default_factory=list)
    sim_times: list = field(default_factory=list)
    walls: list = field(default_factory=list)
    values: dict = field(default_factory=lambda: collections.defaultdict(list))

    def add(self, step: int, sim_time: float, wall: float, **values) -> None:
        self.steps.append(step)
        self.sim_times.append(sim_time)
        self.walls.append(wall)
        for k, v in values.items():
            self.values[k].append(v)

    def __len__(self) -> int:
        return len(self.steps)

    def indexes(self) -> list:
        return [
            rr.TimeColumn(STEP, sequence=np.asarray(self.steps, dtype=np.int64)),
            rr.TimeColumn(SIM_TIME, duration=np.asarray(self.sim_times, dtype=np.float64)),
            rr.TimeColumn(WALL_TIME, timestamp=np.asarray(self.walls, dtype=np.float64)),
        ]


@dataclass
class _PendingVerdict:
    verdict: Verdict
    wall: float
    mark: str | None
    """'start' (the expert takes over at this step), 'end' (hands back at this step) or None."""


class _Actor:
    def __init__(self, actor_id: str, history_steps: int):
        self.id = actor_id
        self.states = _Rows()
        self.subgoal = _Rows()
        self.failures = _Rows()
        self.segments = _Rows()
        self.history: collections.OrderedDict = collections.OrderedDict()
        """(episode, step) -> (x, y, sim_time) of the latest states, to place verdict markers."""
        self.history_steps = history_steps
        self.pending: list[_PendingVerdict] = []
        self.last_point: tuple[int, int, float, float] | None = None
        """(episode, step, x, y) of the previous state: the start of the next path segment."""
        self.takeover: tuple[int, bool] = (-1, False)
        """(episode, takeover) of the last verdict: transitions make the markers."""
        self.has_subgoal = False
        self.frames_stored = 0
        """Labelled frames of this actor's segments the learner stored."""
        self.latest: tuple | None = None
        """(step, sim_time, wall, x, y) of the newest state, for `position`."""
        self.last_verdict: tuple[int, int] = (-1, -1)
        """(episode, step) of the newest verdict: the same one again (a heartbeat, an answer to a resend) is drawn once."""

    def remember(self, episode: int, step: int, x: float, y: float, sim_time: float) -> None:
        self.history[(episode, step)] = (x, y, sim_time)
        while len(self.history) > self.history_steps:
            self.history.popitem(last=False)


class Monitor:
    """Turns decoded messages into Rerun data for one recording (see the module docstring).

    Not thread-safe: one loop calls everything. Times are wall-clock seconds (when the
    message was received); per-step rows are buffered until `flush`.
    """

    def __init__(self, recording: rr.RecordingStream, settings: MonitorSettings | None = None):
        self.rec = recording
        self.settings = settings or MonitorSettings()
        self.counters = MonitorCounters()
        self.actors: dict[str, _Actor] = {}
        self.iteration: int | None = None
        """The learner's iteration, from its schedule (or an ``iteration`` metric): the learner's `iteration` timeline."""
        self.services: dict[tuple[str, str], bool] = {}
        """(role, id) -> whether its liveliness token is there, as last seen."""
        self.roads: set[str] = set()
        """Scenarios whose road is drawn (once each, however many actors drive it)."""
        self._buffered = 0

    # -- inputs ------------------------------------------------------------------------

    def on_state(self, msg: StateMessage, wall: float) -> None:
        f = msg.features
        actor = self._actor(msg.actor_id)
        x, y = float(f.x), float(f.y)
        # `driver` is who drove the previous step, i.e. who brought the car to (x, y):
        # exactly the colour of the point and of the segment that ends there.
        color = EXPERT_COLOR if msg.driver == DRIVER_EXPERT else POLICY_COLOR
        actor.states.add(f.step, f.sim_time, wall, x=x, y=y, color=color, speed=float(f.speed), version=float(msg.policy_version), episode=float(msg.episode))
        last = actor.last_point
        if last is not None and last[0] == msg.episode and last[1] < f.step:
            actor.segments.add(f.step, f.sim_time, wall, strip=((last[2], last[3]), (x, y)), color=color)
        actor.last_point = (msg.episode, f.step, x, y)
        if f.crashed or not f.on_road:
            actor.failures.add(f.step, f.sim_time, wall, x=x, y=y, label="crash" if f.crashed else "off road")
        sub = msg.extra.get("subgoal_distance")
        if sub is not None:
            if type(sub) in (int, float) and math.isfinite(sub):
                actor.subgoal.add(f.step, f.sim_time, wall, value=float(sub))
            else:
                self.counters.ignored_values += 1
        actor.remember(msg.episode, f.step, x, y, f.sim_time)
        actor.latest = (f.step, f.sim_time, wall, x, y)
        self.counters.states += 1
        self._buffered += 1
        if self._buffered >= self.settings.flush_rows:
            self.flush(wall)

    def on_verdict(self, actor_id: str, verdict: Verdict, wall: float) -> None:
        actor = self._actor(actor_id)
        if (verdict.episode, verdict.step) == actor.last_verdict:
            self.counters.repeated += 1
            return
        actor.last_verdict = (verdict.episode, verdict.step)
        episode, was_on = actor.takeover
        if episode != verdict.episode:
            was_on = False  # a new episode starts with the policy driving
        mark = None
        if verdict.takeover and not was_on:
            mark = "start"
        elif was_on and not verdict.takeover:
            mark = "end"
        actor.takeover = (verdict.episode, verdict.takeover)
        actor.pending.append(_PendingVerdict(verdict, wall, mark))
        self.counters.verdicts += 1
        self._buffered += 1
        if self._buffered >= self.settings.flush_rows:
            self.flush(wall)

    def on_metrics(self, msg: MetricsMessage, wall: float) -> None:
        self.counters.metrics += 1
        values = msg.values
        if msg.role == "learner":
            it = values.get("iteration", values.get("learner/iteration"))
            if type(it) is int:
                self.iteration = it
            grad = values.get("learner/gradient_steps")
            self._set_times(wall=wall, iteration=self.iteration, gradient_step=grad if type(grad) is int else None)
            path_of = learner_metric_path
        else:
            self._set_times(wall=wall)

            def path_of(name, role=msg.role, ident=msg.id):
                return service_metric_path(role, ident, name)

        for name, value in values.items():
            if isinstance(value, str):
                self.counters.ignored_values += 1  # short status strings have no plot
                continue
            self.rec.log(path_of(name), rr.Scalars(float(value)))

    def on_camera(self, msg: CameraMessage, wall: float) -> None:
        """A camera frame, framed by a box coloured by who drives (blue policy, orange expert)
        and labelled with the command."""
        self._actor(msg.actor_id)
        self.counters.cameras += 1
        self._set_times(wall=wall, step=msg.step, sim_time=msg.sim_time)
        path = camera_path(msg.actor_id)
        self.rec.log(path, rr.Image(np.ascontiguousarray(msg.frame), color_model="L"))
        h, w = msg.frame.shape
        driver = DRIVER_NAMES[msg.driver]
        self.rec.log(
            f"{path}/driver",
            rr.Boxes2D(
                mins=[[0, 0]], sizes=[[w, h]], colors=[EXPERT_COLOR if msg.driver == DRIVER_EXPERT else POLICY_COLOR],
                radii=[CAMERA_BORDER_RADIUS], labels=[f"{msg.command_name} · {driver}"], show_labels=True,
            ),
        )  # fmt: skip

    def on_road(self, msg: RoadMessage, wall: float) -> None:
        """The road's lines, drawn once per scenario as static data (they hold on every timeline)."""
        if msg.scenario in self.roads:
            return
        if len(self.roads) >= MAX_ROADS:
            self.counters.ignored_values += 1  # made-up scenario names must not grow the recording without end
            return
        self.roads.add(msg.scenario)
        self.counters.roads += 1
        self.rec.log(road_path(msg.scenario), rr.LineStrips2D([np.asarray(line) for line in msg.lines], colors=[ROAD_COLOR], radii=[ROAD_RADIUS]), static=True)
        log.info("road of %s: %d lines", msg.scenario, len(msg.lines))

    def on_summary(self, msg: SummaryMessage, wall: float) -> None:
        """A segment the learner stored: the data set's growth, and per actor what it contributed."""
        actor = self._actor(msg.actor_id)
        self.counters.summaries += 1
        actor.frames_stored += msg.labelled
        self._set_times(wall=wall, iteration=self.iteration)
        self.rec.log("learner/data/frames", rr.Scalars(float(msg.dataset_frames)))
        self.rec.log(actor_scalar_path(msg.actor_id, "frames_stored"), rr.Scalars(float(actor.frames_stored)))
        self.rec.log(
            "learner/segments",
            rr.TextLog(
                f"{msg.segment_id}: {msg.labelled} labelled ({msg.expert} expert, {msg.backtracked} backtracked), "
                f"{msg.mode}, steps {msg.first_step}-{msg.last_step}, version {msg.policy_version}"
            ),
        )

    def on_schedule(self, schedule: ScheduleMessage, wall: float) -> None:
        self.iteration = schedule.iteration
        self._set_times(wall=wall, iteration=schedule.iteration)
        self.rec.log("learner/iteration", rr.Scalars(float(schedule.iteration)))
        self.rec.log("learner/phase", rr.TextLog(f"iteration {schedule.iteration}: {schedule.phase} (version {schedule.version}, {schedule.collect})"))

    def on_alive(self, role: str, ident: str, alive: bool, wall: float) -> None:
        if (role, ident) not in self.services:
            # Every flag's entity is called "alive": name the series after its service.
            self.rec.log(alive_path(role, ident), rr.SeriesLines(names=[f"{role}/{ident}"]), static=True)
        self.services[(role, ident)] = alive
        self._set_times(wall=wall)
        self.rec.log(alive_path(role, ident), rr.Scalars(1.0 if alive else 0.0))

    def log_stats(self, wall: float, dropped: int, received: int) -> None:
        """The monitor's own counters as scalars: ``monitor/dropped`` (inbox overflow), received, refused, ..."""
        self._set_times(wall=wall)
        c = self.counters
        for name, value in (("dropped", dropped), ("received", received), ("refused", c.refused), ("markers_lost", c.markers_lost)):
            self.rec.log(f"monitor/{name}", rr.Scalars(float(value)))

    # -- output ------------------------------------------------------------------------

    @property
    def buffered(self) -> int:
        """State and verdict rows waiting for `flush`."""
        return self._buffered

    def flush(self, wall: float, final: bool = False) -> None:
        """Write the buffered per-step rows; ``final``: also give up on verdicts still waiting for their state."""
        for actor in self.actors.values():
            self._flush_states(actor)
            self._flush_verdicts(actor, wall, final)
        self._buffered = sum(len(a.pending) for a in self.actors.values())

    def close(self, wall: float) -> None:
        self.flush(wall, final=True)

    def forget(self, actor_id: str, wall: float) -> None:
        """Write what is buffered for ``actor_id`` and drop it from memory (its liveliness token went,
        or it made room for another); what was drawn stays in the recording."""
        actor = self.actors.pop(actor_id, None)
        if actor is None:
            return
        self._flush_states(actor)
        self._flush_verdicts(actor, wall, final=True)
        self._buffered = sum(len(a.pending) for a in self.actors.values())

    # -- internals ---------------------------------------------------------------------

    def _actor(self, actor_id: str) -> _Actor:
        actor = self.actors.get(actor_id)
        if actor is None:
            actor = self.actors[actor_id] = _Actor(actor_id, self.settings.history_steps)
            log.info("new actor %s", actor_id)
            color = ACTOR_PALETTE[(len(self.actors) - 1) % len(ACTOR_PALETTE)]
            for what, c, name in (
                ("speed", color, actor_id),
                ("policy_version", color, actor_id),
                ("takeover", EXPERT_COLOR, "takeover"),
                ("danger", TAKEOVER_START_COLOR, "danger"),
            ):
                self.rec.log(actor_scalar_path(actor_id, what), rr.SeriesLines(colors=[c], names=[name]), static=True)
            # The blueprint's map overrides and plots name each actor: re-send it. This
            # resets a live viewer's layout, but only when the fleet grows.
            self.rec.send_blueprint(default_blueprint(list(self.actors)), make_active=True, make_default=True)
        return actor

    def _set_times(
        self, wall: float, step: int | None = None, sim_time: float | None = None, iteration: int | None = None, gradient_step: int | None = None
    ) -> None:
        # The stream's time is sticky: clear it so that no earlier row's step leaks in.
        self.rec.reset_time()
        self.rec.set_time(WALL_TIME, timestamp=wall)
        if step is not None:
            self.rec.set_time(STEP, sequence=step)
        if sim_time is not None:
            self.rec.set_time(SIM_TIME, duration=sim_time)
        if iteration is not None:
            self.rec.set_time(ITERATION, sequence=iteration)
        if gradient_step is not None:
            self.rec.set_time(GRADIENT_STEP, sequence=gradient_step)

    def _send(self, path: str, rows: _Rows, columns) -> None:
        rr.send_columns(path, indexes=rows.indexes(), columns=columns, recording=self.rec)

    def _flush_states(self, actor: _Actor) -> None:
        """Every family of `actor`'s buffered state rows, then its current position."""
        self._flush_trajectory(actor)
        self._flush_path(actor)
        self._flush_subgoal(actor)
        self._flush_failures(actor)
        self._flush_position(actor)

    def _flush_trajectory(self, actor: _Actor) -> None:
        s = actor.states
        if not len(s):
            return
        v = s.values
        xy = np.column_stack([v["x"], v["y"]]).astype(np.float32)
        n = len(s)
        self._send(
            actor_map_path(actor.id, "trajectory"),
            s,
            rr.Points2D.columns(positions=xy, colors=np.asarray(v["color"], dtype=np.uint32), radii=np.full(n, TRAJECTORY_RADIUS, np.float32)),
        )
        self._send(actor_scalar_path(actor.id, "speed"), s, rr.Scalars.columns(scalars=np.asarray(v["speed"])))
        self._send(actor_scalar_path(actor.id, "policy_version"), s, rr.Scalars.columns(scalars=np.asarray(v["version"])))
        self._send(actor_scalar_path(actor.id, "episode"), s, rr.Scalars.columns(scalars=np.asarray(v["episode"])))
        actor.states = _Rows()

    def _flush_path(self, actor: _Actor) -> None:
        seg = actor.segments
        if not len(seg):
            return
        strips = [np.asarray(st, dtype=np.float32) for st in seg.values["strip"]]
        self._send(
            actor_map_path(actor.id, "path"),
            seg,
            rr.LineStrips2D.columns(strips=strips, colors=np.asarray(seg.values["color"], dtype=np.uint32), radii=np.full(len(seg), PATH_RADIUS, np.float32)),
        )
        actor.segments = _Rows()

    def _flush_subgoal(self, actor: _Actor) -> None:
        sub = actor.subgoal
        if not len(sub):
            return
        if not actor.has_subgoal:
            # Styled on the first value only: most policies send none, and a styled
            # entity with no data would still show as an empty series.
            self.rec.log(actor_scalar_path(actor.id, "subgoal_distance"), rr.SeriesLines(colors=[POLICY_COLOR], names=["sub-goal distance"]), static=True)
            actor.has_subgoal = True
        self._send(actor_scalar_path(actor.id, "subgoal_distance"), sub, rr.Scalars.columns(scalars=np.asarray(sub.values["value"])))
        actor.subgoal = _Rows()

    def _flush_failures(self, actor: _Actor) -> None:
        fail = actor.failures
        if not len(fail):
            return
        xy = np.column_stack([fail.values["x"], fail.values["y"]]).astype(np.float32)
        n = len(fail)
        self._send(
            actor_map_path(actor.id, "failures"),
            fail,
            rr.Points2D.columns(
                positions=xy,
                colors=np.full(n, FAILURE_COLOR, np.uint32),
                radii=np.full(n, MARKER_RADIUS, np.float32),
                labels=fail.values["label"],
                show_labels=[False] * n,  # on hover only: dozens of labels hide the road
            ),
        )
        actor.failures = _Rows()

    def _flush_position(self, actor: _Actor) -> None:
        """The current point, once per flush: a downsampled position is all a live view needs."""
        if actor.latest is None:
            return
        step, sim_time, wall, x, y = actor.latest
        self._set_times(wall=wall, step=step, sim_time=sim_time)
        self.rec.log(
            actor_map_path(actor.id, "position"),
            rr.Points2D([[x, y]], colors=[0xFFFFFFFF], radii=[POSITION_RADIUS], labels=[actor.id], show_labels=True),
        )
        actor.latest = None

    def _flush_verdicts(self, actor: _Actor, now: float, final: bool) -> None:
        if not actor.pending:
            return
        placed, marks, late = self._place_verdicts(actor, now, final)
        if len(placed):
            self._send(actor_scalar_path(actor.id, "takeover"), placed, rr.Scalars.columns(scalars=np.asarray(placed.values["takeover"])))
            self._send(actor_scalar_path(actor.id, "danger"), placed, rr.Scalars.columns(scalars=np.asarray(placed.values["danger"])))
        for p in late:
            # No state, so no sim_time: the scalars still go on the step and wall clocks.
            self._set_times(wall=p.wall, step=p.verdict.step)
            self.rec.log(actor_scalar_path(actor.id, "takeover"), rr.Scalars(float(p.verdict.takeover)))
            self.rec.log(actor_scalar_path(actor.id, "danger"), rr.Scalars(float(p.verdict.danger)))
        if len(marks):
            self._send_marks(actor, marks)

    def _place_verdicts(self, actor: _Actor, now: float, final: bool) -> tuple[_Rows, _Rows, list[_PendingVerdict]]:
        """Sort `actor`'s pending verdicts: placed at their state's position (rows, and the
        takeover marks among them), late (their state never came), or still waiting (kept)."""
        placed, marks, late, waiting = _Rows(), _Rows(), [], []
        for p in actor.pending:
            v = p.verdict
            where = actor.history.get((v.episode, v.step))
            if where is None and not final and now - p.wall < self.settings.verdict_wait_s:
                waiting.append(p)  # its state may still be on the way (another subscription)
                continue
            if where is None:
                late.append(p)
                if p.mark is not None:
                    self.counters.markers_lost += 1
                    log.warning("no state for %s episode %d step %d: takeover %s not marked", actor.id, v.episode, v.step, p.mark)
                continue
            x, y, sim_time = where
            placed.add(v.step, sim_time, p.wall, takeover=float(v.takeover), danger=float(v.danger))
            if p.mark is not None:
                marks.add(v.step, sim_time, p.wall, x=x, y=y, mark=p.mark)
        if len(waiting) > self.settings.flush_rows // 2:
            # States lost in bulk (a flood): stop re-checking a growing backlog at every flush.
            cut = len(waiting) - self.settings.flush_rows // 2
            for p in waiting[:cut]:
                late.append(p)
                if p.mark is not None:
                    self.counters.markers_lost += 1
            waiting = waiting[cut:]
        actor.pending = waiting
        return placed, marks, late

    def _send_marks(self, actor: _Actor, marks: _Rows) -> None:
        """Takeover starts (red) and hand-backs (green) on the map."""
        starts = [m == "start" for m in marks.values["mark"]]
        n = len(marks)
        self._send(
            actor_map_path(actor.id, "takeovers"),
            marks,
            rr.Points2D.columns(
                positions=np.column_stack([marks.values["x"], marks.values["y"]]).astype(np.float32),
                colors=np.asarray([TAKEOVER_START_COLOR if s else TAKEOVER_END_COLOR for s in starts], dtype=np.uint32),
                radii=np.full(n, MARKER_RADIUS, np.float32),
                labels=["takeover" if s else "hand-back" for s in starts],
                show_labels=[False] * n,  # on hover only: dozens of labels hide the road
            ),
        )
