"""The monitor on the bus (`lfi monitor`): subscribes to a run's telemetry and draws it in Rerun.

It subscribes (and never publishes anything but its liveliness token and, once, where
its live viewer is, on ``monitor/<id>/metrics``: ``viewer/address``, ``viewer/web``;
so it cannot slow an actor) to ``lfi/<run>/actor/*/state``, ``actor/*/camera``, ``actor/*/road``,
``lfi/<run>/overseer/*/command``, ``lfi/<run>/*/*/metrics``, ``learner/schedule``,
``learner/segments`` and the liveliness tokens under ``lfi/<run>/alive/**``; at start
it asks the actors' road queryables and the learner's schedule queryable, so a monitor
that starts late (or restarts) draws the road and knows the iteration at once. Weights are not subscribed to: they are megabytes each,
and the learner's metrics carry ``learner/version``. Zenoh's callbacks only put the
sample into a bounded `Inbox` (dropping the oldest when it is full, and counting);
`MonitorService.run` drains it, decodes, hands each message to the pure `Monitor`
and flushes it to the recording, which is always ``runs/<run>/monitor.rrd``. What it
keeps per actor is bounded and follows liveliness: only actors whose liveliness token is
there are drawn, at most ``max_actors`` of them (a `Roster`, common/roster.py); messages
of any other id are counted (``unconfirmed``) and dropped, and an actor whose token goes
is written out and forgotten (`Monitor.forget`). A message
that fails validation, or whose key names another actor than its payload, is logged,
counted (``monitor/refused``) and dropped::

    with open_session(options) as session:
        MonitorService(session, "r1", runs_dir="runs").run(stop_event)
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from pathlib import Path

import zenoh

from common import keys
from common.bus import declare_alive, put_reliable, watch_alive
from common.codec import (
    CodecError,
    decode_camera,
    decode_metrics,
    decode_road,
    decode_schedule,
    decode_state,
    decode_summary,
    decode_verdict,
    encode_metrics,
)
from common.roster import Roster
from services.monitor.inbox import Inbox
from services.monitor.monitor import Monitor, MonitorSettings
from services.monitor.viewer import RRD_NAME, Recording, ViewerSettings, open_recording

log = logging.getLogger(__name__)

STATE, VERDICT, METRICS, SCHEDULE = "state", "verdict", "metrics", "schedule"
CAMERA, ROAD, SUMMARY = "camera", "road", "summary"


def _key_chunks(run: str, key: str) -> list[str]:
    prefix = f"{keys.ROOT}/{run}/"
    return key[len(prefix) :].split("/") if key.startswith(prefix) else []


class MonitorService:
    """One run's monitor: subscriptions, the inbox, the loop, and the recording it owns."""

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        runs_dir: str | Path = "runs",
        settings: MonitorSettings | None = None,
        viewer: ViewerSettings | None = None,
        monitor_id: str = "main",
        recording: Recording | None = None,
    ):
        """``recording``: one already opened with `open_recording` (the CLI does, to fail on a
        viewer problem before joining the bus); else it is opened here. The service closes it."""
        self.session, self.run_name = session, keys.validate_name(run, "run")
        self.monitor_id = keys.validate_name(monitor_id, "monitor id")
        self.settings = settings or MonitorSettings()
        self.path = Path(runs_dir) / run / RRD_NAME if recording is None else recording.path
        self.recording: Recording = recording if recording is not None else open_recording(run, self.path, viewer)
        self.monitor = Monitor(self.recording.stream, self.settings)
        self.inbox = Inbox(self.settings.queue_size)
        self.roster = Roster(self.settings.roster)
        self.received = 0
        self._closed = False
        self._subs = []
        try:
            for kind, key in (
                (STATE, keys.all_actor_states(run)),
                (VERDICT, keys.all_overseer_commands(run)),
                (METRICS, keys.all_metrics(run)),
                (SCHEDULE, keys.learner_schedule(run)),
                (CAMERA, keys.all_actor_cameras(run)),
                (ROAD, keys.all_actor_roads(run)),
                (SUMMARY, keys.learner_segments(run)),
            ):
                self._subs.append(session.declare_subscriber(key, self._enqueue(kind)))
            for kind, key in ((ROAD, keys.all_actor_roads(run)), (SCHEDULE, keys.learner_schedule(run))):
                self._ask(kind, key)
            self._alive = watch_alive(session, run)  # rare events: their own FIFO, never dropped with the telemetry
            self._token = declare_alive(session, run, "monitor", self.monitor_id)
            self._announce_viewer()
        except BaseException:
            self.close()
            raise
        log.info("monitoring lfi/%s (queue %d, flush every %.2f s) into %s", run, self.settings.queue_size, self.settings.flush_every_s, self.path)

    def _announce_viewer(self) -> None:
        """Say where the live viewer is (`lfi up` shows it in the terminal, where the log is not seen)."""
        where = {"viewer/address": self.recording.address, "viewer/web": self.recording.web}
        values = {name: value for name, value in where.items() if value is not None}
        if values:
            put_reliable(self.session, keys.metrics(self.run_name, "monitor", self.monitor_id), encode_metrics("monitor", self.monitor_id, values))

    def _enqueue(self, kind: str):
        offer = self.inbox.offer

        def callback(sample: zenoh.Sample) -> None:
            # On a Zenoh thread: only enqueue. Decoding here would hold up the session's
            # receive path, and through the router, the publishers.
            offer((kind, sample, time.time()))

        return callback

    def _ask(self, kind: str, key: str) -> None:
        """Query `key` without waiting; the replies join the inbox like samples."""
        offer = self.inbox.offer

        def on_reply(reply) -> None:
            if reply.ok is not None:
                offer((kind, reply.ok, time.time()))

        self.session.get(key, on_reply, timeout=2.0)

    # -- the loop -------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        s = self.settings
        last_flush = last_stats = last_report = time.monotonic()
        reported_drops = 0
        try:
            while not stop.is_set():
                for kind, sample, wall in self.inbox.drain(max_items=1024, timeout=0.05):
                    self.handle(kind, sample, wall)
                self._follow_liveliness()
                now = time.monotonic()
                if now - last_flush >= s.flush_every_s or self.monitor.buffered >= s.flush_rows:
                    self.monitor.flush(time.time())
                    last_flush = now
                if now - last_stats >= s.stats_every_s:
                    self.monitor.log_stats(time.time(), self.inbox.dropped, self.received)
                    last_stats = now
                dropped = self.inbox.dropped
                if now - last_report >= s.report_every_s or dropped > reported_drops and now - last_report >= 1.0:
                    self._report(dropped)
                    reported_drops, last_report = dropped, now
        finally:
            self.close()

    def handle(self, kind: str, sample: zenoh.Sample, wall: float) -> None:
        """Decode one received sample and hand it to the monitor; refuse (count, log) a bad one."""
        self.received += 1
        key = str(sample.key_expr)
        try:
            payload = sample.payload.to_bytes()
            if kind == STATE:
                actor_id = keys.parse_actor_state(self.run_name, key)
                state = decode_state(payload)
                if state.actor_id != actor_id:
                    raise CodecError(f"state of {state.actor_id!r} published on the key of {actor_id!r}")
                if self._admit(actor_id):
                    self.monitor.on_state(state, wall)
            elif kind == VERDICT:
                chunks = _key_chunks(self.run_name, key)
                actor_id, verdict = decode_verdict(payload)
                if len(chunks) != 3 or chunks[0] != "overseer" or chunks[1] != actor_id:
                    raise CodecError(f"verdict for {actor_id!r} on another key")
                if self._admit(actor_id):
                    self.monitor.on_verdict(actor_id, verdict, wall)
            elif kind == METRICS:
                chunks = _key_chunks(self.run_name, key)
                msg = decode_metrics(payload)
                if chunks[:2] != [msg.role, msg.id]:
                    raise CodecError(f"metrics of {msg.role}/{msg.id} on another key")
                self.monitor.on_metrics(msg, wall)
            elif kind == SCHEDULE:
                self.monitor.on_schedule(decode_schedule(payload), wall)
            elif kind == CAMERA:
                camera = decode_camera(payload)
                if keys.parse_actor_key(self.run_name, key, "camera") != camera.actor_id:
                    raise CodecError(f"camera of {camera.actor_id!r} on another key")
                if self._admit(camera.actor_id):
                    self.monitor.on_camera(camera, wall)
            elif kind == ROAD:
                road = decode_road(payload)
                if keys.parse_actor_key(self.run_name, key, "road") != road.actor_id:
                    raise CodecError(f"road of {road.actor_id!r} on another key")
                self.monitor.on_road(road, wall)
            elif kind == SUMMARY:
                summary = decode_summary(payload)
                if self._admit(summary.actor_id):
                    self.monitor.on_summary(summary, wall)
        except (CodecError, keys.KeyNameError) as e:
            self.monitor.counters.refused += 1
            log.warning("refused a %s on %s: %s", kind, key, e)

    def _admit(self, actor_id: str) -> bool:
        """May this actor's message be drawn? Only while its liveliness token is there (a made-up id never
        is: drawing it would cost entities, memory and file); refusals are counted."""
        if self.roster.is_alive(actor_id):
            return True
        self.monitor.counters.unconfirmed += 1
        return False

    def _follow_liveliness(self) -> None:
        for event in self._alive.poll():
            self.monitor.on_alive(event.role, event.ident, event.alive, time.time())
            if event.role == "actor":
                self.roster.on_alive(event.ident, event.alive, time.monotonic())
        self._forget_gone()

    def _forget_gone(self) -> None:
        for actor_id in self.roster.gone():
            self.monitor.forget(actor_id, time.time())

    def _report(self, dropped: int) -> None:
        c = self.monitor.counters
        level = logging.WARNING if dropped else logging.INFO
        log.log(
            level,
            "received %d (states %d, verdicts %d, metrics %d), refused %d, dropped %d (inbox full), actors %d (%d messages of actors without a token)",
            self.received, c.states, c.verdicts, c.metrics, c.refused, dropped, len(self.monitor.actors), c.unconfirmed,
        )  # fmt: skip

    def close(self) -> None:
        """Undeclare everything, write what is buffered and the last counters, finish the .rrd."""
        if self._closed:
            return
        self._closed = True
        for sub in self._subs:
            with contextlib.suppress(zenoh.ZError):  # the session closed first
                sub.undeclare()
        if hasattr(self, "_alive"):
            self._alive.close()
        if hasattr(self, "_token"):
            with contextlib.suppress(zenoh.ZError):
                self._token.undeclare()
        try:
            # What arrived before the undeclare is still worth drawing.
            for kind, sample, wall in self.inbox.drain(max_items=len(self.inbox) + 1, timeout=0):
                self.handle(kind, sample, wall)
            now = time.time()
            self.monitor.close(now)
            self.monitor.log_stats(now, self.inbox.dropped, self.received)
            self._report(self.inbox.dropped)
        finally:
            self.recording.close()
        log.info("saved %s", self.path)
