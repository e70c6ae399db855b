"""The learner on the bus (`lfi learner`): ingests segments, runs the schedule, publishes weights.

It owns the run's data set (`SegmentStore` under ``runs/<run>/dataset``) and the
`Learner`, and answers four keys:

- ``learner/ingest/<actor>`` (query): a segment; the reply is the acknowledgement, sent
  after the segment is durable (`IngestServer`); duplicates are acknowledged, stored
  once; a segment not of the data set's shape, not its sender's, too big or over its
  sender's quota is refused (services/learner/admission.py), and so is a stored
  record that does not fit when the data set is opened.
- ``learner/weights``: every new version is put here, signed with the run's key
  (``runs/<run>/signing/``, made on the first start and kept on ``--resume``;
  common/signing.py), and a queryable returns the latest (late joiners, restarted actors).
- ``learner/schedule``: what the actors drive next, put on every change and returned
  by a queryable.
- ``learner/report/<actor>`` (query): an actor's account of a phase, sent once all its
  segments are acknowledged; the reply acknowledges it. A report (or a segment) of
  another actor than the key's is refused: the access-control list binds each actor's
  user to its own keys (common/acl.py), so the key names the sender.

For the monitor it puts a summary of every stored segment on ``learner/segments``
and, on ``learner/main/metrics``, its counters and losses every 2 s and each
iteration's metrics line (``iteration/<name>``).

Two schedules. ``sync`` is the paper's protocol: every live actor demonstrates
(iteration 0), then drives iteration i with version i; the learner waits for each live
actor's report — an actor that dies is dropped from the barrier with a log line, and
so is one that has not reported within the phase timeout — then trains and publishes
version i + 1. ``async``: after the demonstrations, actors drive continuously and take
weights as they come; each time reports have come in, the learner writes a metrics line,
and it trains a round of ``publish_every`` gradient steps for each line but the last,
one line ahead (the first as the drive begins, not after the first reports), publishing
a version after the round and, with ``publish_interval_s``, whenever the round has
trained that long (the same steps, published sooner). Both bound the time from a
takeover to weights trained on it (common/latency.py, whose ``stored``, ``sampled`` and
``published`` events the learner puts on its metrics key).

Either way it writes the same ``runs/<run>/metrics.jsonl`` as `lfi experiment`, built
from the actors' reports, and its resolved settings to ``runs/<run>/config.toml``
(which `lfi learner --config` reads back), and reports policy lag (versions
between the learner and the weights that drove each stored segment).

All Zenoh callbacks only enqueue; everything is answered from the service's loop,
also between gradient steps while training.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable

import zenoh

from common import keys, latency
from common.bus import Mailbox, declare_alive, put_reliable, watch_alive
from common.codec import (
    CodecError,
    ReportMessage,
    ScheduleMessage,
    decode_report,
    encode_ack,
    encode_metrics,
    encode_schedule,
    encode_summary,
    encode_weights,
    summarize_segment,
)
from common.durable import DiskFull, disk_full_at
from common.metrics import RolloutMetrics
from common.segment import Segment
from common.settings import CONFIG_NAME, dump
from common.signing import WeightsSigner
from common.weights import fingerprint
from services.learner.admission import DatasetSpec, IngestQuota
from services.learner.dataset import SegmentStore
from services.learner.ingest import IngestServer
from services.learner.learner import Learner
from services.learner.run import append_metrics, iteration_line, read_metrics, store_frames
from services.learner.sample_classes import expert_labels
from services.learner.settings import LearnerServiceSettings

log = logging.getLogger(__name__)


IDLE_WAIT_S = 0.25
"""The longest the loop sleeps waiting for the bus: anything arriving wakes it at once (`common.bus.Mailbox`), so this
only bounds how soon it sees a deadline pass or the stop flag set (a few wake-ups a second when idle, not a hundred)."""


class Stopped(Exception):
    """The service was asked to stop."""


class BarrierTimeout(RuntimeError):
    """A sync phase timed out `phase_attempts` times in a row without a single report."""


class LearnerService:
    def __init__(self, session: zenoh.Session, settings: LearnerServiceSettings, resume: bool = False):
        """`resume`: continue the run found in runs/<run> instead of refusing to overwrite it."""
        self.settings = settings.resolved()
        self.session, self.s = session, self.settings.experiment
        assert self.s.run is not None, "resolved() names the run"
        self.run_name = keys.validate_name(self.s.run, "run")
        self.run_dir = self.s.run_dir
        metrics_path = self.run_dir / "metrics.jsonl"
        if metrics_path.exists() and not resume:
            raise FileExistsError(f"{self.run_dir} already holds a run; resume it or choose another run name")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with disk_full_at(self.run_dir / CONFIG_NAME):
            dump(self.settings, self.run_dir / CONFIG_NAME)
        self.metrics_path = metrics_path
        self.signer = WeightsSigner.for_run(self.run_dir, self.run_name)
        spec = DatasetSpec.of(self.s.learner.model, self.settings.ingest)
        self.store = SegmentStore(self.run_dir / "dataset", admit=spec.check)
        self.learner = Learner(self.s.learner, self.store)
        if resume:
            self.learner.restore(self.run_dir / "checkpoints")
        self.stop = threading.Event()
        self._token = declare_alive(session, self.run_name, "learner", "main")
        self.wake = threading.Event()
        """Set by every mailbox below as something lands: what the loop sleeps on."""
        self.ingest = IngestServer.for_dataset(session, self.run_name, spec, IngestQuota(self.settings.ingest), wake=self.wake)
        self._weights_key, self._schedule_key = keys.learner_weights(self.run_name), keys.learner_schedule(self.run_name)
        self._weights_box, self._schedule_box, self._report_box = (Mailbox(self.wake, 64) for _ in range(3))
        self._alive_box = Mailbox(self.wake, 1024)
        self._weights_q = session.declare_queryable(self._weights_key, self._weights_box.handler, complete=True)
        self._schedule_q = session.declare_queryable(self._schedule_key, self._schedule_box.handler, complete=True)
        self._report_q = session.declare_queryable(keys.all_learner_reports(self.run_name), self._report_box.handler, complete=True)
        self._alive = watch_alive(session, self.run_name, self._alive_box.put)
        self.actors: set[str] = set()
        self.reports: list[ReportMessage] = []
        self.weights_bytes: bytes | None = None
        self.schedule_msg: ScheduleMessage | None = None
        self.schedule_bytes: bytes | None = None
        self.lags: list[int] = []
        self._expert_frames = 0
        """Labels the expert gave (`expert_labels`) in the segments stored since the last metrics line."""
        self.dropped_reports = 0
        self._last_metrics = 0.0
        log.info(
            "learner for run %s (%s schedule, %s policy, %s collection) in %s", self.run_name, settings.schedule, self.s.policy, self.s.collect, self.run_dir
        )

    # -- the bus ------------------------------------------------------------------------
    def pump(self, timeout: float = 0.0) -> None:
        """Answer everything waiting: segments, weight and schedule queries, reports, liveliness. With ``timeout``,
        and nothing waiting, first sleep until something arrives (the shared wake event) or the timeout passes."""
        self.ingest.serve_pending(self.store, self._on_segment, timeout=timeout)  # the one sleep: on self.wake
        _answer_latest(self._weights_box, self.weights_bytes)
        _answer_latest(self._schedule_box, self.schedule_bytes)
        while (query := self._report_box.try_recv()) is not None:
            with query:
                self._answer_report(query)
        while (event := self._alive_box.try_recv()) is not None:
            if event.role != "actor":
                continue
            if event.alive and event.ident not in self.actors:
                log.info("actor %s joined", event.ident)
                self.actors.add(event.ident)
            elif not event.alive and event.ident in self.actors:
                log.warning("actor %s is gone (its liveliness token vanished)", event.ident)
                self.actors.discard(event.ident)
        if time.monotonic() - self._last_metrics > 2.0:
            self._publish_metrics()
        if self.stop.is_set():
            raise Stopped

    def _on_segment(self, segment: Segment, added: bool) -> None:
        self.learner.on_stored(segment, added)
        if added:
            self._expert_frames += expert_labels(segment)
            at = time.time()
            self.lags.append(max(self.learner.version, 0) - segment.version)
            summary = summarize_segment(segment, store_frames(self.learner))
            put_reliable(self.session, keys.learner_segments(self.run_name), encode_summary(summary))
            self._say(latency.stored(segment.actor_id, segment.episode, segment.steps[0], segment.steps[-1], len(self.store), at))

    def _say(self, values: dict) -> None:
        """A latency event (common/latency.py) on the learner's metrics key."""
        put_reliable(self.session, keys.metrics(self.run_name, "learner", "main"), encode_metrics("learner", "main", values))

    def _publish_iteration(self, line: dict) -> None:
        """An iteration's metrics line on the bus (``iteration/<name>``), for the monitor's iteration plots."""
        put_reliable(self.session, keys.metrics(self.run_name, "learner", "main"), encode_metrics("learner", "main", iteration_values(line)))

    def _answer_report(self, query: zenoh.Query) -> None:
        payload = query.payload
        try:
            if payload is None:
                raise CodecError("report without payload")
            report = decode_report(payload.to_bytes())
            sender = keys.parse_learner_key(self.run_name, str(query.key_expr), "report")
            if report.actor_id != sender:
                raise CodecError(f"a report of actor {report.actor_id!r} on the key of {sender!r}")
        except (CodecError, keys.KeyNameError) as e:
            self.dropped_reports += 1
            log.warning("dropped a report on %s: %s", query.key_expr, e)
            query.reply_err(str(e)[:500].encode())
            return
        self.reports.append(report)
        query.reply(query.key_expr, encode_ack(f"report/{report.actor_id}/{report.iteration}/{report.phase}", stored=True, duplicate=False))

    def publish_weights(self) -> None:
        payload = self.learner.weights(bf16=self.settings.weights_bf16)
        self.weights_bytes = self.signer.sign(encode_weights(payload, self.s.policy, fingerprint(self.learner.model)))
        put_reliable(self.session, self._weights_key, self.weights_bytes)
        log.info("published version %d (%.1f MB)", self.learner.version, len(self.weights_bytes) / 1e6)

    def publish_schedule(self, iteration: int, phase: str, version: int, minutes: float, collect: str, continuous: bool = False) -> None:
        b = self.s.backtrack
        self.schedule_msg = ScheduleMessage(
            iteration=iteration,
            phase=phase,
            version=version,
            minutes=minutes,
            collect=collect,
            k=b.k,
            m=b.m,
            m_post=b.post,
            demo_segment_steps=b.demo_segment_steps,
            continuous=continuous,
        )
        self.schedule_bytes = encode_schedule(self.schedule_msg)
        put_reliable(self.session, self._schedule_key, self.schedule_bytes)
        log.info("schedule: iteration %d, %s (version %d, %.1f min, %s)", iteration, phase, version, minutes, collect)

    # -- the schedules ------------------------------------------------------------------
    def run(self) -> list[dict]:
        try:
            if self.learner.version >= 0:
                self.publish_weights()
            self._wait_for_actors()
            if self.learner.version < 0:
                self.phase(0, "demonstrate", -1, self.s.bc_minutes, "demo")
                self.train(self.s.learner.bc_steps)
            lines = self.run_sync() if self.settings.schedule == "sync" else self.run_async()
            self.publish_schedule(len(lines), "done", self.learner.version, 0.0, self.s.collect)
            linger = time.monotonic() + 2.0  # let the actors hear "done"
            while time.monotonic() < linger:
                self.pump(timeout=min(IDLE_WAIT_S, max(linger - time.monotonic(), 0.0)))
            return lines
        except Stopped:
            log.info("stopping")
            return read_metrics(self.metrics_path)
        finally:
            self.close()

    def run_sync(self) -> list[dict]:
        lines = read_metrics(self.metrics_path)
        for iteration in range(len(lines), self.s.iterations):
            if self.learner.version < iteration:
                self.train(self.s.learner.round_steps(store_frames(self.learner)))
            start, frames, segments = time.perf_counter(), store_frames(self.learner), len(self.store)
            self.lags, self._expert_frames = [], 0
            reports = self.phase(iteration, "drive", iteration, self.s.minutes_per_iteration, self.s.collect)
            line = self._line(iteration, reports, frames, segments, time.perf_counter() - start)
            self.until_room("the metrics line", append_metrics, self.metrics_path, line)
            self._publish_iteration(line)
            lines.append(line)
            log.info("iteration %d: %.1f m without intervention (%d actors)", iteration, line["distance_without_intervention"], line["actors"])
        return lines

    def run_async(self) -> list[dict]:
        lines = read_metrics(self.metrics_path)
        self.reports, self.lags, self._expert_frames = [], [], 0
        self.publish_schedule(len(lines), "drive", self.learner.version, self.s.minutes_per_iteration, self.s.collect, continuous=True)
        start, frames, segments = time.perf_counter(), store_frames(self.learner), len(self.store)
        # A round for each line but the last, as many as ever, one line ahead: the first as the drive begins
        # (not after the first reports, while the first takeovers wait), the (r + 1)-th once r lines are written.
        first, rounds, most = len(lines), 0, self.s.iterations - len(lines) - 1
        while len(lines) < self.s.iterations:
            self.pump(timeout=0.0 if rounds < min(len(lines) - first + 1, most) else IDLE_WAIT_S)  # sleeps only with no round to train
            if self.reports:
                version = self.learner.version
                reports, self.reports = self.reports, []
                line = self._line(len(lines), reports, frames, segments, time.perf_counter() - start, version=version)
                self.until_room("the metrics line", append_metrics, self.metrics_path, line)
                self._publish_iteration(line)
                lines.append(line)
                start, frames, segments, self.lags = time.perf_counter(), store_frames(self.learner), len(self.store), []
                self._expert_frames = 0
            if rounds < min(len(lines) - first + 1, most):
                self.train_round(self.settings.publish_every)
                rounds += 1
        return lines

    def phase(self, iteration: int, phase: str, version: int, minutes: float, collect: str) -> list[ReportMessage]:
        """Schedule a phase and wait for every live actor's report of it (the sync barrier).

        An actor that dies is dropped at once, one that has not reported after the phase
        timeout at the timeout. With no report at all by then, the phase is announced again
        (an actor may have missed it while the bus was down) and the timeout runs again;
        after `LearnerServiceSettings.phase_attempts` such timeouts, `BarrierTimeout`."""
        self.publish_schedule(iteration, phase, version, minutes, collect)
        expected = set(self.actors)
        got: dict[str, ReportMessage] = {}
        timeout_s = self.settings.phase_timeout_s
        deadline, attempt = time.monotonic() + timeout_s, 1
        said = time.monotonic()
        while True:
            self.pump(timeout=IDLE_WAIT_S)
            for report in self.reports:
                if (report.iteration, report.phase) == (iteration, phase):
                    got[report.actor_id] = report
                    expected.add(report.actor_id)
                else:
                    log.info("ignoring a late report of iteration %d %s from %s", report.iteration, report.phase, report.actor_id)
            self.reports = []
            expected |= self.actors  # a newcomer sees the schedule and drives this phase too
            for gone in expected - self.actors - got.keys():
                log.warning("dropping actor %s from iteration %d (%s): it died before reporting", gone, iteration, phase)
                expected.discard(gone)
            if got and expected <= got.keys():
                return list(got.values())
            if time.monotonic() > deadline and got:
                for late in expected - got.keys():
                    log.warning("dropping actor %s from iteration %d (%s): no report after %.0f s", late, iteration, phase, timeout_s)
                return list(got.values())
            if time.monotonic() > deadline:
                attempt = self._no_report(iteration, phase, attempt)
                self.publish_schedule(iteration, phase, version, minutes, collect)
                deadline = time.monotonic() + timeout_s
            if not expected and time.monotonic() - said > 5.0:
                log.warning("iteration %d (%s): no actor alive; waiting for one", iteration, phase)
                said = time.monotonic()

    def _no_report(self, iteration: int, phase: str, attempt: int) -> int:
        """The phase timed out with no report at all: say so; the next attempt's number, or `BarrierTimeout` after the last."""
        s = self.settings
        alive = ", ".join(sorted(self.actors)) or "none"
        if attempt >= s.phase_attempts:
            raise BarrierTimeout(
                f"iteration {iteration} ({phase}): no actor reported in {attempt} x {s.phase_timeout_s:.0f} s (actors alive: {alive}); "
                f"giving up at version {self.learner.version} (lfi learner --resume continues from its checkpoint)"
            )
        log.error(
            "iteration %d (%s): no report from any actor in %.0f s (actors alive: %s); announcing the phase again (attempt %d of %d)",
            iteration, phase, s.phase_timeout_s, alive, attempt + 1, s.phase_attempts,
        )  # fmt: skip
        return attempt + 1

    def train(self, steps: int, max_s: float | None = None) -> None:
        """Train `steps` gradient steps (or those that fit in `max_s` seconds), then publish the next version."""
        most = "" if max_s is None else f" (or for {max_s:g} s)"
        log.info("training %d steps%s on %d frames for version %d", steps, most, store_frames(self.learner), self.learner.version + 1)
        self.learner.train(steps, between_steps=lambda: self.pump(), on_refresh=self._on_refresh, max_s=max_s)
        self.learner.publish()
        self.until_room(f"the checkpoint of version {self.learner.version}", self.learner.save, self.run_dir / "checkpoints")
        self.publish_weights()
        self._say(latency.published(self.learner.version, len(self.learner.sampler), time.time()))

    def _on_refresh(self) -> None:
        """The next gradient step draws from a sampler rebuilt over new segments."""
        self._say(latency.sampled(len(self.learner.sampler), time.time()))

    def train_round(self, steps: int) -> None:
        """async: a round of `steps` gradient steps, publishing a version every `publish_interval_s` of it and after its last step."""
        interval = self.settings.publish_interval_s or None
        left = steps
        while left > 0:
            before = self.learner.gradient_steps
            self.train(left, max_s=interval)
            left -= self.learner.gradient_steps - before

    def until_room(self, what: str, write: Callable[..., object], *args) -> None:
        """`until_room` with this service's wait, answering the bus while it waits."""
        until_room(what, write, *args, wait_s=self.settings.disk_full_wait_s, pump=lambda: self.pump(timeout=IDLE_WAIT_S))

    def close(self) -> None:
        self.ingest.close()
        for q in (self._weights_q, self._schedule_q, self._report_q):
            q.undeclare()
        self._alive.close()
        self._token.undeclare()
        self.store.close()

    # -- internals ---------------------------------------------------------------------
    def _wait_for_actors(self) -> None:
        said = 0.0
        while len(self.actors) < self.settings.min_actors:
            self.pump(timeout=IDLE_WAIT_S)
            if time.monotonic() - said > 5.0:
                log.info("waiting for %d actor(s) (have %d)", self.settings.min_actors, len(self.actors))
                said = time.monotonic()

    def _line(self, iteration, reports, frames_before, segments_before, drive_s, version=None) -> dict:
        metrics = RolloutMetrics()
        for report in sorted(reports, key=lambda r: r.actor_id):
            metrics = metrics.merged(RolloutMetrics(**{k: v for k, v in report.metrics.items() if k in _ROLLOUT_FIELDS}))
        line = iteration_line(
            iteration,
            iteration if version is None else version,
            metrics,
            store_frames(self.learner) - frames_before,
            len(self.store) - segments_before,
            self._expert_frames,
            self.learner,
            drive_s,
        )
        line["actors"] = len(reports)
        line["policy_lag"] = _lag_stats(self.lags)
        return line

    def _publish_metrics(self) -> None:
        self._last_metrics = time.monotonic()
        c = self.ingest.counters
        values = {
            "learner/version": self.learner.version,
            "learner/gradient_steps": self.learner.gradient_steps,
            "data/segments": len(self.store),
            "data/frames": store_frames(self.learner),
            "ingest/received": c.received,
            "ingest/stored": c.stored,
            "ingest/duplicates": c.duplicates,
            "ingest/rejected": c.rejected,
            "ingest/over_quota": c.over_quota,
            "ingest/mismatched": c.mismatched,
            "actors/alive": len(self.actors),
            **{f"losses/{k}": v for k, v in self.learner.last_terms.items()},
            **{f"lag/{k}": v for k, v in _lag_stats(self.lags).items()},
        }
        put_reliable(self.session, keys.metrics(self.run_name, "learner", "main"), encode_metrics("learner", "main", values))


def until_room(what: str, write: Callable[..., object], *args, wait_s: float, pump: Callable[[], None]) -> None:
    """Run `write(*args)`; while it finds the disk full, say so once and pause, calling `pump` meanwhile, before each new try."""
    said = False
    while True:
        try:
            write(*args)
        except DiskFull as e:
            if not said:
                log.error("%s: the run pauses until there is room (%s is tried again every %.0f s; actors keep their segments)", e, what, wait_s)
                said = True
            pause = time.monotonic() + wait_s
            while time.monotonic() < pause:
                pump()
            continue
        if said:
            log.info("there is room again: %s is written; the run goes on", what)
        return


def _answer_latest(box: Mailbox, data: bytes | None) -> None:
    """Answer every waiting query with the latest published message, or say there is none yet."""
    while (query := box.try_recv()) is not None:
        with query:
            if data is None:
                query.reply_err(b"nothing published yet")
            else:
                query.reply(query.key_expr, data)


_ROLLOUT_FIELDS = {f.name for f in dataclasses.fields(RolloutMetrics)} - {"kept"}


def _lag_stats(lags: list[int]) -> dict:
    if not lags:
        return {"min": 0, "mean": 0.0, "max": 0}
    return {"min": min(lags), "mean": sum(lags) / len(lags), "max": max(lags)}


def iteration_values(line: dict) -> dict:
    """A metrics line as the learner's metrics values (``iteration/<name>``): its finite
    numbers, its losses, and the device and precision it trained on and in (the table's
    last line, `services.learner.run.trained_line`, as `lfi up --connect` prints it)."""
    values = {"iteration": line["iteration"]}
    for name, value in line.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            values[f"iteration/{name}"] = value
    for name in ("device", "precision"):
        if isinstance(line.get(name), str):
            values[f"iteration/{name}"] = line[name]
    for name, value in (line.get("losses") or {}).items():
        if isinstance(value, (int, float)) and math.isfinite(value):
            values[f"iteration/losses/{name}"] = value
    return values
