"""The actor on the bus (`lfi actor`): one vehicle driving the phases the learner schedules.

The pure `Actor` loop drives; this module connects it to the bus:

- `BusOverseerLink` publishes each step's state on ``actor/<id>/state`` and waits for
  the verdict for that very step on ``overseer/<id>/command`` (lockstep: simulators
  only step once the overseer has spoken; with no overseer alive the car does not
  drive, and says so). A state whose verdict does not come is sent again, with a
  doubling wait, so a message lost while a router or the overseer restarts costs
  seconds; after `LinkSettings.verdict_timeout_s` the actor ends (`OverseerSilent`).
- `WeightSubscriber` (Acme's variable client, services/actor/weight_subscriber.py) keeps
  the newest weights that arrived on ``learner/weights`` and asks the learner's
  queryable for the latest at start, so a late or restarted actor drives the current
  policy; `update(policy)` swaps them in between steps, never inside one, and refuses
  weights not signed by the run's key (``--weights-key``), too far ahead, or that do
  not fit the model.
- `SegmentShipper` spools every segment to disk and delivers it to the learner until
  acknowledged; a phase's report goes out only once its segments are all acknowledged.
- `ScheduleFollower` reads ``learner/schedule``: which phase to drive (the experts'
  demonstrations, or version i under oversight), for how long, with which collection
  mode. In the sync schedule the actor drives each phase once and waits for the next;
  in the async schedule it keeps driving, swapping in weights as they come.
- An e-stop on ``actor/<id>/estop`` (a query from `lfi estop`, or a put) brakes the
  vehicle and ends the actor; a query is answered with an acknowledgement after the
  brake. When the last overseer's liveliness token goes, a vehicle with a watchdog
  brakes at once (`Vehicle.fault`) rather than wait out its watchdog.
- `PhaseProgress` puts the phase's progress (steps, steps/s, takeovers, at the end the
  verdict round trip) on ``actor/<id>/metrics`` for `lfi up`, `lfi bench` and the monitor;
  the same key carries, timed by this host's clock, the start of each takeover while the
  policy drives and each swap of weights (the ``takeover`` and ``swapped`` events of
  common/latency.py), never waiting to send them.

Seeds follow the in-process experiment exactly (demonstration: the actor's seed;
iteration i: `iteration_seed(seed, i)`), so one actor on the bus collects what
`lfi experiment` collects in one process.
"""

from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from common import keys, latency
from common.backends import backend_kind
from common.bus import STATE_PRIORITY, AliveEvent, declare_alive, latest_publisher, put_latest, put_reliable, watch_alive
from common.codec import (
    CameraMessage,
    CodecError,
    ReportMessage,
    RoadMessage,
    ScheduleMessage,
    decode_ack,
    decode_estop,
    decode_schedule,
    decode_verdict,
    encode_ack,
    encode_camera,
    encode_metrics,
    encode_report,
    encode_road,
    encode_state,
)
from common.collection import BacktrackSettings
from common.driving import DRIVER_EXPERT, DRIVER_POLICY, Features, Verdict
from common.models import ModelSettings
from common.oversight import overseer_profile
from common.seeding import demonstration_seed, iteration_seed
from common.signing import public_key_path
from services.actor.actor import Actor
from services.actor.backends import backend_info, make_vehicle
from services.actor.backtracker import PIECE_STEPS, Backtracker
from services.actor.noise import SteeringNoise
from services.actor.policies import LearnedPolicy, ZeroPolicy
from services.actor.progress import PhaseProgress
from services.actor.settings import ActorServiceSettings, LinkSettings
from services.actor.shipper import SegmentShipper
from services.actor.steering_limit import policy_steering_limit
from services.actor.weight_subscriber import WeightSubscriber

log = logging.getLogger(__name__)


CONTINUOUS_SEEDS = 1_000_000
"""Async chunks take iteration-seed indices from here on, clear of any sync iteration's."""


class Stopped(Exception):
    """The service was asked to stop while waiting."""


class OverseerSilent(RuntimeError):
    """Lockstep: no verdict came for a state, sent again and again, for `LinkSettings.verdict_timeout_s`."""


RESEND_MAX_S = 4.0


class BusOverseerLink:
    """The overseer at the other end of the bus; see the module docstring.

    States go out without waiting (a `common.bus.latest_publisher`, their own priority, express):
    no slow subscriber can hold the actor up, and in lockstep a state or verdict that is
    lost is made good by sending the state again (`LinkSettings.resend_s`, doubling); the
    overseer answers a state it has judged with the same verdict. A vehicle with a
    watchdog says its time in each state (``extra["watchdog_s"]``), and the overseer
    sends it heartbeats. Verdicts are decoded on Zenoh's thread (they are small) so that
    `on_verdict` - a real truck's watchdog - is fed the moment a valid one arrives, even
    while the control loop is busy; the loop reads them from a queue."""

    def __init__(self, session: zenoh.Session, run: str, actor_id: str, stop: threading.Event, settings: LinkSettings | None = None, realtime: bool = False):
        self.session, self.actor_id, self.stop, self.realtime = session, actor_id, stop, realtime
        self.settings = settings or LinkSettings()
        self.state_key = keys.actor_state(run, actor_id)
        self.policy_version, self.driver = -1, 0
        self.extra: dict = {}
        self.watchdog_s: float | None = None
        """The vehicle's watchdog time, if it has one: said in every state, so the overseer sends heartbeats."""
        self.dropped = 0
        self.resent = 0
        self.on_verdict = None
        """Called (on Zenoh's thread) as each valid verdict for this actor arrives (`Vehicle.heartbeat`)."""
        self.round_trips: list[float] = []
        """Seconds from each state's put to its verdict's arrival."""
        self._sent_at: dict[int, float] = {}
        self._payload = b""
        self._newest: Verdict | None = None
        self._heard_at = time.monotonic()
        self._inbox: queue.Queue = queue.Queue()
        self._publisher = latest_publisher(session, self.state_key, express=True, priority=STATE_PRIORITY)
        self._subscriber = session.declare_subscriber(keys.overseer_command(run, actor_id), self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        arrived = time.perf_counter()
        try:
            actor_id, verdict = decode_verdict(sample.payload.to_bytes())
            if actor_id != self.actor_id:
                raise CodecError(f"a verdict for {actor_id!r} on the key of {self.actor_id!r}")
        except CodecError as e:
            self._inbox.put((arrived, e))
            return
        self._heard_at = time.monotonic()
        if self.on_verdict is not None:
            self.on_verdict()
        self._inbox.put((arrived, verdict))

    def send(self, episode: int, features: Features, demonstrate: bool = False) -> None:
        extra = dict(self.extra, demonstrate=int(demonstrate))
        if self.watchdog_s is not None:
            extra["watchdog_s"] = float(self.watchdog_s)
        self._payload = encode_state(self.actor_id, episode, features, extra, policy_version=self.policy_version, driver=self.driver)
        if len(self._sent_at) > 64:
            self._sent_at.clear()
        self._sent_at[features.step] = time.perf_counter()
        self._put()

    def _put(self) -> None:
        # Never waits: the control loop (real time) and a lockstep step (which sends again) both go on.
        self._publisher.put(self._payload)

    def _next(self, timeout: float) -> Verdict | None:
        """The next valid verdict from the queue, or None if none came within `timeout`."""
        while True:
            try:
                arrived, item = self._inbox.get(timeout=timeout)
            except queue.Empty:
                return None
            if isinstance(item, CodecError):
                self.dropped += 1
                log.warning("dropped a verdict: %s", item)
                continue
            sent = self._sent_at.pop(item.step, None)
            if sent is not None:
                self.round_trips.append(arrived - sent)
            return item

    def receive(self, episode: int, step: int) -> Verdict:
        """The verdict for (episode, step); the state is sent again while it does not come (`LinkSettings`)."""
        s = self.settings
        start = time.monotonic()
        resend_at, backoff, said, tries = start + s.resend_s, s.resend_s, False, 0
        while True:
            verdict = self._next(timeout=0.05)
            if verdict is not None:
                self._newest = verdict
                if (verdict.episode, verdict.step) == (episode, step):
                    if said or tries:
                        log.info("the overseer answers again (episode %d step %d, after %.1f s)", episode, step, time.monotonic() - start)
                    self.driver = int(verdict.takeover)
                    return verdict
                continue  # a verdict for an earlier step (a second overseer, a heartbeat, an answer to a resend): not ours now
            if self.stop.is_set():
                raise Stopped
            now = time.monotonic()
            if now - start >= s.verdict_wait_log_s and not said:
                log.warning("no verdict for episode %d step %d after %.0f s: is an overseer running? The car waits.", episode, step, now - start)
                said = True
            if now - start >= s.verdict_timeout_s:
                raise OverseerSilent(
                    f"no verdict for episode {episode} step {step} in {s.verdict_timeout_s:.0f} s, its state sent {self.resent} times: no overseer answers"
                )
            if now >= resend_at:
                self.resent += 1
                tries += 1
                log.warning("no verdict for episode %d step %d after %.1f s: sending its state again", episode, step, now - start)
                self._put()
                backoff = min(2 * backoff, RESEND_MAX_S)
                resend_at = now + backoff

    def opinion(self) -> np.ndarray | None:
        """None: the expert's opinion at a step it does not drive stays with the overseer (dagger runs in one process)."""
        return None

    def latest(self, episode: int) -> Verdict | None:
        """Real time: the newest verdict that has arrived for `episode` (the latest one wins)."""
        if self.stop.is_set():
            raise Stopped
        while (verdict := self._next(timeout=0.0)) is not None:
            self._newest = verdict
        v = self._newest
        if v is None or v.episode != episode:
            return None
        self.driver = int(v.takeover)
        return v

    def silent_s(self) -> float:
        """Seconds since the last valid verdict arrived."""
        return time.monotonic() - self._heard_at

    def close(self) -> None:
        self._subscriber.undeclare()
        self._publisher.undeclare()


class Telemetry:
    """What the actor shows the monitor beyond its states.

    - ``actor/<id>/camera``: the newest frame the policy saw, with the step's command
      and driver, every `camera_every_s` of driving (put without waiting: under load
      Zenoh drops frames, never the actor's step rate);
    - ``actor/<id>/road``: the road's static lines, put when the actor first drives a
      scenario; a queryable answers monitors that start later.
    """

    def __init__(self, session: zenoh.Session, run: str, actor_id: str, camera_every_s: float):
        self.session, self.actor_id, self.camera_every_s = session, actor_id, camera_every_s
        self.camera_key, self.road_key = keys.actor_camera(run, actor_id), keys.actor_road(run, actor_id)
        self._road: bytes | None = None
        self._road_scenario: str | None = None
        self._camera_due: tuple[int, float] = (-1, 0.0)
        self._queryable = session.declare_queryable(self.road_key, self._on_query)

    def on_step(self, vehicle, info: dict) -> None:
        if vehicle.scenario != self._road_scenario:
            self._road_scenario = vehicle.scenario
            self._publish_road(vehicle)
        if self.camera_every_s > 0:
            self._maybe_send_camera(vehicle, info["step"])

    def _publish_road(self, vehicle) -> None:
        lines = [line for line in vehicle.road_lines() if len(line) >= 2]
        if not lines:
            return
        try:
            self._road = encode_road(RoadMessage(actor_id=self.actor_id, scenario=vehicle.scenario, lines=tuple(lines)))
        except CodecError as e:
            log.warning("the road of %s does not fit a message: %s", vehicle.scenario, e)
            return
        put_reliable(self.session, self.road_key, self._road)

    def _maybe_send_camera(self, vehicle, step) -> None:
        episode = vehicle.episode
        due_episode, due_time = self._camera_due
        if episode == due_episode and step.sim_time < due_time - 1e-9:
            return
        self._camera_due = (episode, step.sim_time + self.camera_every_s)
        msg = CameraMessage(
            actor_id=self.actor_id,
            episode=episode,
            step=step.step,
            sim_time=step.sim_time,
            command=step.command,
            command_name=vehicle.commands[step.command],
            driver=step.driver,
            frame=step.frames[-1],
        )
        put_latest(self.session, self.camera_key, encode_camera(msg))

    def _on_query(self, query: zenoh.Query) -> None:
        if self._road is not None:
            query.reply(self.road_key, self._road)

    def close(self) -> None:
        self._queryable.undeclare()


class ScheduleFollower:
    """The learner's latest schedule: subscribed, and asked for at start and while waiting.

    Asking again while waiting makes good a schedule put while the bus was down (a router
    restarted): an answer counts as an announcement only if it differs from the latest."""

    ASK_EVERY_S = 5.0

    def __init__(self, session: zenoh.Session, run: str):
        self.session, self.key = session, keys.learner_schedule(run)
        self._latest: ScheduleMessage | None = None
        self._heard = 0
        self._changed = threading.Condition()
        self._subscriber = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample, asked: bool = False) -> None:
        try:
            schedule = decode_schedule(sample.payload.to_bytes())
        except CodecError as e:
            log.warning("dropped a schedule on %s: %s", self.key, e)
            return
        with self._changed:
            if asked and schedule == self._latest:
                return  # the one we know: not a new announcement
            self._latest = schedule
            self._heard += 1
            self._changed.notify_all()

    @property
    def latest(self) -> ScheduleMessage | None:
        with self._changed:
            return self._latest

    def next_after(self, heard: int, stop: threading.Event) -> tuple[int, ScheduleMessage]:
        """Wait for a schedule announced after the `heard`-th one; return (its number, it).

        Counting announcements, not contents, lets a restarted learner's identical
        re-announcement be noticed."""
        asked, waited, said = 0.0, 0.0, 0.0
        while not stop.is_set():
            with self._changed:
                if self._heard > heard and self._latest is not None:
                    return self._heard, self._latest
                self._changed.wait(0.1)
            waited += 0.1
            # Nothing heard yet: ask each second; else now and then, for a put lost while the bus was down.
            if waited - asked >= (1.0 if self._latest is None else self.ASK_EVERY_S):
                self.ask()
                asked = waited
            if self._latest is None and waited - said >= 5.0:
                log.info("waiting for the learner's schedule on %s", self.key)
                said = waited
        raise Stopped

    def ask(self) -> None:
        for reply in self.session.get(self.key, timeout=1.0):
            if reply.ok is not None:
                self._on_sample(reply.ok, asked=True)

    def close(self) -> None:
        self._subscriber.undeclare()


class ActorService:
    def __init__(self, session: zenoh.Session, settings: ActorServiceSettings):
        self.session, self.settings = session, settings
        s = settings
        keys.validate_name(s.actor_id, "actor id")
        self.info = backend_info(s.vehicle)
        self.assumed_jerk_mps3 = overseer_profile(backend_kind(s.vehicle.backend).overseer_profile).danger.policy_jerk_mps3
        """What the overseer of this backend's scale assumes of the policy's steering (the actor holds it to that)."""
        self.model_settings = ModelSettings(
            policy=s.policy,
            encoder=s.encoder,
            frame_stack=self.info.frame_stack,
            frame_size=self.info.frame_size,
            n_commands=len(self.info.commands),
        )
        spool = Path(s.spool_dir) if s.spool_dir else Path(s.runs_dir) / s.run / "spool" / s.actor_id
        self._token = declare_alive(session, s.run, "actor", s.actor_id)
        self.stop = threading.Event()
        self.link = BusOverseerLink(session, s.run, s.actor_id, self.stop, s.link, realtime=self.info.realtime)
        key = Path(s.weights_key) if s.weights_key else public_key_path(Path(s.runs_dir) / s.run)
        self.policy = LearnedPolicy(self.model_settings)
        self.weights = WeightSubscriber(session, s.run, s.policy, key_path=key, max_version_jump=s.max_version_jump, policy=self.policy)
        self.schedule = ScheduleFollower(session, s.run)
        self.shipper = SegmentShipper(session, s.run, spool, actor_id=s.actor_id)
        self._reports: dict[tuple[int, str], ReportMessage] = {}
        self.telemetry = Telemetry(session, s.run, s.actor_id, s.camera_every_s)
        self.vehicle = None
        """The vehicle being driven now (None between phases)."""
        estop_key = keys.actor_estop(s.run, s.actor_id)
        self._estop_sub = session.declare_subscriber(estop_key, self._on_estop)
        self._estop_q = session.declare_queryable(estop_key, self._on_estop_query)
        self._overseers: set[str] = set()
        self._alive = watch_alive(session, s.run, self._on_alive, role="overseer")
        clock = "real time" if self.info.realtime else "lockstep"
        log.info("actor %s drives %s (%s, %d commands, seed %d), spool %s", s.actor_id, s.vehicle.backend, clock, len(self.info.commands), s.seed, spool)

    def run(self, stop: threading.Event | None = None) -> None:
        """Drive what the learner schedules until it says done or `stop` is set."""
        if stop is not None:

            def relay(outer: threading.Event) -> None:
                outer.wait()
                self.stop.set()

            threading.Thread(target=relay, args=(stop,), daemon=True).start()
        heard = 0
        try:
            self.weights.fetch_latest()
            while True:
                heard, schedule = self.schedule.next_after(heard, self.stop)
                if schedule.phase == "done":
                    log.info("the learner says the run is over")
                    return
                phase = (schedule.iteration, schedule.phase)
                if phase in self._reports:
                    # Announced again: a restarted learner lost our report. Our segments
                    # are all acknowledged; say so once more.
                    self.report(self._reports[phase])
                elif schedule.continuous:
                    self.drive_continuously(schedule)
                else:
                    self.drive_phase(schedule)
        except Stopped:
            log.info("stopping")
        finally:
            self.close()

    def drive_continuously(self, schedule: ScheduleMessage) -> None:
        """Async schedule: drive `minutes` at a time and report, until the schedule changes.

        Chunks draw episode seeds from a range of their own per process start, so a
        restarted actor never reuses an episode id (its new data would be dropped as
        duplicates) - async runs are not meant to be reproducible anyway."""
        incarnation = int(time.time()) % 1_000_000
        chunk = 0
        while self.schedule.latest == schedule and not self.stop.is_set():
            self.drive_phase(dataclasses.replace(schedule, iteration=chunk), seed_index=CONTINUOUS_SEEDS + incarnation * 10_000 + chunk)
            chunk += 1

    def drive_phase(self, schedule: ScheduleMessage, seed_index: int | None = None) -> None:
        s = self.settings
        demonstrating = schedule.phase == "demonstrate"
        if not demonstrating:
            self._wait_for_version(schedule.version)
        seed = demonstration_seed(s.seed) if demonstrating else iteration_seed(s.seed, schedule.iteration if seed_index is None else seed_index)
        backtrack = BacktrackSettings(mode=schedule.collect, m=schedule.m, m_post=schedule.m_post, k=schedule.k, demo_segment_steps=schedule.demo_segment_steps)
        cut = 0

        def ship(segment):
            nonlocal cut
            self.shipper.ship(segment)
            cut += 1

        vehicle = make_vehicle(s.vehicle, seed)
        vehicle.connect()
        self.vehicle = vehicle
        self.link.on_verdict, self.weights.on_refused, self.policy.on_refused = vehicle.heartbeat, vehicle.fault, vehicle.fault
        self.link.watchdog_s = vehicle.watchdog_s
        policy = ZeroPolicy() if demonstrating else self.policy
        self.policy.track_subgoals(schedule.k)
        self.link.extra = {}
        progress = PhaseProgress(self.session, s.run, s.actor_id, schedule.iteration, schedule.phase)
        previous = (-1, DRIVER_POLICY)  # (episode, driver) of the step before

        def on_step(info: dict) -> None:
            nonlocal previous
            self.telemetry.on_step(vehicle, info)
            progress.on_step(actor.metrics)
            step = info["step"]
            if step.driver == DRIVER_EXPERT and previous != (vehicle.episode, DRIVER_EXPERT) and not demonstrating:
                self._say(latency.takeover(vehicle.episode, step.step, time.time()))
            previous = (vehicle.episode, step.driver)

        actor = Actor(
            s.actor_id,
            vehicle,
            policy,
            self.link,
            [Backtracker(backtrack, ship, s.actor_id, piece_steps=PIECE_STEPS if schedule.continuous else None)],
            on_step=on_step,
            between_steps=None if demonstrating else self._between_steps,
            demonstration=SteeringNoise(s.noise, seed=s.seed) if demonstrating else None,
            silence_s=s.silence_s,
            steering_limit=policy_steering_limit(
                overseer_profile(backend_kind(s.vehicle.backend).overseer_profile).danger.policy_jerk_mps3, vehicle.control_hz
            ),
        )
        log.info("iteration %d: %s for %.1f simulated minutes (seed %d)", schedule.iteration, schedule.phase, schedule.minutes, seed)
        self.link.policy_version = policy.version
        self.link.round_trips = []
        try:
            metrics = actor.run(schedule.minutes * 60.0)
        finally:
            self.link.on_verdict = self.weights.on_refused = self.policy.on_refused = None
            self.vehicle = None
            vehicle.disconnect()
        done = progress.finish(metrics, self.link.round_trips)
        log.info(
            "iteration %d (%s): drove %d steps in %.2f s (%.1f steps/s); verdict round trip p50 %.2f ms, p99 %.2f ms",
            schedule.iteration,
            schedule.phase,
            metrics.steps,
            done["drive/wall_s"],
            done["drive/steps_per_s"],
            done["verdict/rtt_p50_ms"],
            done["verdict/rtt_p99_ms"],
        )
        said = 0.0
        while not self.shipper.wait_empty(timeout=1.0):
            if self.stop.is_set():
                raise Stopped
            if time.monotonic() - said >= 30.0:  # a learner whose disk is full can take long: no line per second
                log.info("waiting for the learner to acknowledge %d segments", self.shipper.pending())
                said = time.monotonic()
        values = {k: v for k, v in metrics.to_dict().items() if k != "kept"}
        report = ReportMessage(actor_id=s.actor_id, iteration=schedule.iteration, phase=schedule.phase, segments=cut, metrics=values)
        self._reports[(schedule.iteration, schedule.phase)] = report
        self.report(report)

    def report(self, report: ReportMessage) -> None:
        """Deliver a phase report to the learner, retrying until it is acknowledged."""
        key, payload, delay = keys.learner_report(self.settings.run, report.actor_id), encode_report(report), 0.1
        while not self.stop.is_set():
            for reply in self.session.get(key, payload=payload, timeout=5.0):
                if reply.ok is not None:
                    try:
                        decode_ack(reply.ok.payload.to_bytes())
                        log.info("iteration %d: reported %s (%d segments)", report.iteration, report.phase, report.segments)
                        return
                    except CodecError as e:
                        log.warning("bad report ack: %s", e)
            time.sleep(delay)
            delay = min(2 * delay, 5.0)
        raise Stopped

    def _on_estop(self, sample: zenoh.Sample) -> None:
        """An e-stop put on our key (no one to acknowledge it to): stop, as `_estop` says."""
        self._estop(sample.payload.to_bytes(), str(sample.key_expr))

    def _on_estop_query(self, query: zenoh.Query) -> None:
        """`lfi estop`: stop, then acknowledge, so the operator knows the vehicle has braked."""
        with query:
            payload = query.payload
            reason = self._estop(b"" if payload is None else payload.to_bytes(), str(query.key_expr))
            if reason is None:
                query.reply_err(b"malformed e-stop")
            else:
                query.reply(query.key_expr, encode_ack(f"estop/{self.settings.actor_id}", stored=True, duplicate=False))

    def _estop(self, payload: bytes, key: str) -> str | None:
        """On Zenoh's thread, at once: brake (and latch, on a vehicle that can), then stop the actor.
        The vehicle stays stopped; restart the actor to drive again. The reason, or None for a malformed e-stop."""
        try:
            msg = decode_estop(payload)
            if msg.actor_id != self.settings.actor_id:
                raise CodecError(f"an e-stop for {msg.actor_id!r} on the key of {self.settings.actor_id!r}")
        except CodecError as e:
            log.error("dropped a malformed e-stop on %s: %s", key, e)
            return None
        vehicle = self.vehicle
        if vehicle is not None:
            vehicle.estop(msg.reason)  # the truck latches its watchdog: braked until a person resets it
        log.error("E-STOP (%s): the vehicle is stopped and the actor ends; restart it to drive again", msg.reason)
        self.stop.set()
        return msg.reason

    def _on_alive(self, event: AliveEvent) -> None:
        """On Zenoh's thread: when the last overseer's token goes, a vehicle with a watchdog brakes at once
        (a dead overseer is known within milliseconds on its host; the watchdog would take its whole time)."""
        if event.role != "overseer":
            return
        if event.alive:
            self._overseers.add(event.ident)
            return
        self._overseers.discard(event.ident)
        vehicle = self.vehicle
        if not self._overseers and vehicle is not None:
            vehicle.fault(f"overseer {event.ident} is gone and no other is on the bus")

    def close(self) -> None:
        self._alive.close()
        self._estop_q.undeclare()
        self._estop_sub.undeclare()
        for part in (self.shipper, self.link, self.weights, self.schedule, self.telemetry):
            part.close()
        self._token.undeclare()

    def _between_steps(self) -> None:
        if self.weights.update(self.policy):
            self._say(latency.swapped(self.policy.version, time.time()))
        self.link.policy_version = self.policy.version  # also after the policy gave up a version that failed
        # The distance of the step just taken travels with the next step's state.
        subgoals = self.policy.subgoals
        self.link.extra = {} if subgoals is None or subgoals.latest is None else {"subgoal_distance": subgoals.latest}

    def _say(self, values: dict) -> None:
        """A latency event (common/latency.py) on this actor's metrics key; never waits (dropped under congestion)."""
        put_latest(self.session, keys.metrics(self.settings.run, "actor", self.settings.actor_id), encode_metrics("actor", self.settings.actor_id, values))

    def _wait_for_version(self, version: int) -> None:
        asked = 0.0
        while True:
            self._between_steps()
            if self.policy.version >= version:
                break
            refused = max(self.policy.refused_up_to, self.weights.unconfirmed if self.weights.unconfirmed is not None else -1)
            if refused >= version:
                log.warning("weights version %d was refused; driving this phase with version %d", refused, self.policy.version)
                break
            if self.stop.wait(0.05):
                raise Stopped
            if time.monotonic() - asked > 2.0:  # the put may have gone by before we listened
                log.info("waiting for weights version %d (have %d)", version, self.policy.version)
                self.weights.fetch_latest()
                asked = time.monotonic()
        self.link.policy_version = self.policy.version
