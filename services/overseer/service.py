"""The overseer on the bus (`lfi overseer`): judges every actor's steps and sends verdicts.

It subscribes to ``lfi/<run>/actor/*/state``, runs the pure `Overseer` on each state
(the same per-vehicle decision as in one process) and puts the verdict for that step on
``lfi/<run>/overseer/<actor>/command`` through a `common.bus.safety_publisher` (its own
priority, sent at once, never held up by a slow subscriber such as a paused monitor). A state
message that fails validation is logged with its key, counted and dropped.
An actor may ask for a demonstration step (``extra["demonstrate"] = 1``: iteration 0's
expert driving); the expert then drives that step whatever the danger.

What it keeps is bounded and follows liveliness. States wait in a `StateInbox`
(services/overseer/inbox.py): the newest per actor, actors with a liveliness token
first. A `Roster` (common/roster.py) admits at most ``max_actors`` ids; an actor whose
token goes, or an id that never shows one within the grace, is forgotten. Per actor it
keeps its newest verdict: a state sent again (a lockstep actor that got no verdict:
the verdict or the state was lost) is answered with that same verdict, never judged
twice; and a vehicle with a watchdog (its states say ``extra["watchdog_s"]``, e.g. the
truck) gets that verdict again every ``heartbeat_s`` while its states keep coming, so its
watchdog can be short and still never starve between control steps.

A person can oversee instead (`HumanOverseer`, services/overseer/human.py): the
same verdicts, but only for the actor the person watches; states of other actors get
no verdict from this service at all, so another overseer can answer them. Between
states the person's input device is read (a keyboard window must keep pumping events).
The service knows either only through the `Overseer` protocol (services/overseer/protocol.py).

The Zenoh callbacks only enqueue; `OverseerService.run` does the work::

    with open_session(options) as session:
        OverseerService(session, run="r1", settings=OverseerSettings()).run(stop_event)
        # or: OverseerService(session, "r1", overseer=HumanOverseer(device), overseer_id="human")
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from typing import cast

import zenoh

from common import keys
from common.bus import declare_alive, put_latest, safety_publisher, watch_alive
from common.codec import CodecError, StateMessage, decode_state, encode_metrics, encode_verdict
from common.oversight import OverseerSettings
from common.roster import Roster, RosterSettings
from services.overseer import protocol
from services.overseer.inbox import StateInbox
from services.overseer.overseer import Overseer

log = logging.getLogger(__name__)

METRICS_EVERY_S = 2.0
STATES_FRESH_S = 1.0
"""Heartbeats go to a vehicle only while its newest state is younger than this: one whose states
stop (its link to us is down, or it stands between phases) gets none, and its watchdog brakes."""
WARN_LINES, WARN_EVERY_S = 10, 1.0
"""Refused states are logged at most this many lines per this many seconds (a flood of them would flood the log)."""


@dataclasses.dataclass
class OverseerCounters:
    states: int = 0
    verdicts: int = 0
    takeover_verdicts: int = 0
    dropped: int = 0
    """State messages refused (malformed, wrong key, out of order)."""
    resent: int = 0
    """States sent again (the actor got no verdict) answered with the verdict already given."""
    heartbeats: int = 0
    """Verdicts put again to a vehicle with a watchdog, between its states."""
    crowded: int = 0
    """States of an id refused because `max_actors` ids with liveliness tokens are kept already."""


@dataclasses.dataclass
class _Latest:
    """One actor's newest verdict, as put, and when its states came."""

    episode: int
    step: int
    payload: bytes
    put_at: float
    heard_at: float
    watchdog_s: float | None


class OverseerService:
    """The simulated `Overseer` made from `settings`, or the `overseer` given (a `HumanOverseer`, say)."""

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        settings: OverseerSettings | None = None,
        overseer_id: str = "sim",
        overseer: protocol.Overseer | None = None,
        skip: frozenset[str] | set[str] = frozenset(),
        roster: RosterSettings | None = None,
        heartbeat_s: float = 0.05,
    ):
        """``skip``: actors this overseer leaves to another (a person watching them): their states get no verdict from here.
        ``roster``: how many actors it keeps state for; ``heartbeat_s``: how often a vehicle with a watchdog hears its verdict again."""
        if settings is not None and overseer is not None:
            raise ValueError("give the simulated overseer's settings or an overseer, not both")
        if not heartbeat_s > 0:
            raise ValueError(f"heartbeat_s must be > 0, got {heartbeat_s}")
        self.session, self.run_name, self.overseer_id = session, run, keys.validate_name(overseer_id, "overseer id")
        self.overseer: protocol.Overseer = overseer if overseer is not None else Overseer(settings or OverseerSettings())
        self.skip = frozenset(keys.validate_name(a, "actor id") for a in skip)
        self.heartbeat_s = heartbeat_s
        self.counters = OverseerCounters()
        self.roster = Roster(roster)
        self.inbox = StateInbox(capacity=4 * self.roster.settings.max_actors)
        self._latest: dict[str, _Latest] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        """Each admitted actor's verdict publisher, declared at its first verdict and undeclared when it is forgotten."""
        self._warn_window, self._warned, self._unwarned = 0.0, 0, 0
        self._token = declare_alive(session, run, "overseer", overseer_id)
        offer = self.inbox.offer
        # On Zenoh's thread: only enqueue, under the key (one actor's states share a key).
        self._subscriber = session.declare_subscriber(keys.all_actor_states(run), lambda sample: offer(str(sample.key_expr), sample))
        self._alive = watch_alive(session, run)
        log.info("overseeing %s: %s", keys.all_actor_states(run), self.overseer.describe())

    def run(self, stop: threading.Event) -> None:
        last_metrics = last_expire = time.monotonic()
        wait = min(0.1, self.heartbeat_s / 2)
        try:
            while not stop.is_set():
                item = self.inbox.take(timeout=wait)
                if item is not None:
                    self.handle(cast(zenoh.Sample, item[1]))
                self.overseer.idle()  # also while only other actors' states arrive: a window must keep answering
                now = time.monotonic()
                self._follow_liveliness(now)
                self._heartbeats(now)
                if now - last_expire > 1.0:
                    self.roster.expire(now)
                    self._forget_gone()
                    last_expire = now
                if now - last_metrics > METRICS_EVERY_S:
                    self._publish_metrics()
                    last_metrics = now
        finally:
            self.close()

    def handle(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            actor_id = keys.parse_actor_state(self.run_name, key)
            state = decode_state(sample.payload.to_bytes())
            if state.actor_id != actor_id:
                raise CodecError(f"state of {state.actor_id!r} published on the key of {actor_id!r}")
            if actor_id in self.skip or not self.overseer.watches(actor_id):
                return  # another overseer's vehicle: no verdict, so that one's is the only answer
            now = time.monotonic()
            if not self.roster.admit(actor_id, now):
                self.counters.crowded += 1
                self._warn("no room for actor %s: %d actors with liveliness tokens are overseen already", actor_id, self.roster.settings.max_actors)
                return
            self._forget_gone()
            if self._answer_again(actor_id, state, now):
                return
            verdict = self.overseer.judge(actor_id, state.episode, state.features, demonstrate=bool(state.extra.get("demonstrate")))
        except (CodecError, ValueError) as e:
            self.counters.dropped += 1
            self._warn("dropped a state on %s: %s", key, e)
            return
        self.counters.states += 1
        payload = encode_verdict(actor_id, verdict)
        self._put(actor_id, payload)
        self._latest[actor_id] = _Latest(state.episode, verdict.step, payload, time.monotonic(), now, _watchdog_s(state))
        self.counters.verdicts += 1
        self.counters.takeover_verdicts += verdict.takeover

    def close(self) -> None:
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._publishers.clear()
        self._subscriber.undeclare()
        self._alive.close()
        self._token.undeclare()

    # -- internals ---------------------------------------------------------------------
    def _put(self, actor_id: str, payload: bytes) -> None:
        publisher = self._publishers.get(actor_id)
        if publisher is None:
            publisher = self._publishers[actor_id] = safety_publisher(self.session, keys.overseer_command(self.run_name, actor_id))
        publisher.put(payload)

    def _answer_again(self, actor_id: str, state: StateMessage, now: float) -> bool:
        """A state already judged (sent again: its verdict was lost, or the state was): put the same verdict again."""
        latest = self._latest.get(actor_id)
        if latest is None or (latest.episode, latest.step) != (state.episode, state.features.step):
            return False
        self._put(actor_id, latest.payload)
        latest.put_at = latest.heard_at = now
        self.counters.resent += 1
        log.info("%s sent step %d of episode %d again: answered with the verdict given", actor_id, latest.step, latest.episode)
        return True

    def _heartbeats(self, now: float) -> None:
        """The newest verdict again to each vehicle with a watchdog whose states keep coming."""
        for actor_id, latest in self._latest.items():
            if latest.watchdog_s is None or now - latest.heard_at > STATES_FRESH_S or now - latest.put_at < self.heartbeat_s:
                continue
            self._put(actor_id, latest.payload)
            latest.put_at = now
            self.counters.heartbeats += 1

    def _follow_liveliness(self, now: float) -> None:
        for event in self._alive.poll():
            if event.role != "actor":
                continue
            self.roster.on_alive(event.ident, event.alive, now)
            if event.alive and self.roster.is_alive(event.ident):
                self.inbox.prefer(keys.actor_state(self.run_name, event.ident), True)
            elif not event.alive:
                log.info("actor %s is gone; forgetting it", event.ident)
        self._forget_gone()

    def _forget_gone(self) -> None:
        for actor_id in self.roster.gone():
            self.overseer.forget(actor_id)
            self._latest.pop(actor_id, None)
            publisher = self._publishers.pop(actor_id, None)
            if publisher is not None:
                publisher.undeclare()
            self.inbox.discard(keys.actor_state(self.run_name, actor_id))

    def _warn(self, message: str, *args) -> None:
        now = time.monotonic()
        if now - self._warn_window >= WARN_EVERY_S:
            if self._unwarned:
                log.warning("... and %d more refused states not logged", self._unwarned)
            self._warn_window, self._warned, self._unwarned = now, 0, 0
        if self._warned >= WARN_LINES:
            self._unwarned += 1
            return
        self._warned += 1
        log.warning(message, *args)

    def _publish_metrics(self) -> None:
        values = {f"overseer/{k}": v for k, v in dataclasses.asdict(self.counters).items()}
        values |= {
            "overseer/actors": len(self.roster),
            "overseer/inbox_dropped": self.inbox.counters.dropped,
            "overseer/superseded": self.inbox.counters.superseded,
        }
        # Never a blocking put from this session: at the router it would hold up the verdicts behind it
        # while a subscriber of the metrics (a paused monitor) does not read. Counters can be dropped.
        put_latest(self.session, keys.metrics(self.run_name, "overseer", self.overseer_id), encode_metrics("overseer", self.overseer_id, values))


def _watchdog_s(state: StateMessage) -> float | None:
    """The watchdog time a vehicle says it has (``extra["watchdog_s"]``), if it is a sane one."""
    value = state.extra.get("watchdog_s")
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
        return None
    return float(value)
