"""Zenoh session helpers shared by every service: options, sessions, liveliness, reliable puts.

This module owns how a process joins the bus. `ZenohOptions` is the one block of
Zenoh settings every command takes (mode, connect, listen, config file, scouting,
lease, and the credentials file it logs in with: `common.credentials`); `zenoh_options` builds it from CLI values (declared on a typer command with
`ConnectOption`, `ListenOption`, `ModeOption`, `ZenohConfigOption`); `zenoh_config` turns it into a
`zenoh.Config`; `open_session` opens a session that is closed whatever happens (a
process still holding a callback subscriber hangs at interpreter exit, even after an
uncaught exception).
`declare_alive` / `watch_alive` are crash detection over liveliness tokens, and
`put_reliable` is a put that is never silently dropped under load (the default
congestion control drops); `put_safety` is the verdicts' and e-stops' put, which no slow
subscriber can hold up; `safety_publisher` and `latest_publisher` declare those puts once
for a key put again and again (verdicts, states). Service loops receive through FIFO channels so that Zenoh's
threads only enqueue and the loop does the work::

    options = zenoh_options(connect=["tcp/127.0.0.1:7447"])
    with open_session(options) as session:
        token = declare_alive(session, run, "actor", "car-0")
        with watch_alive(session, run) as watch:
            ...
            for event in watch.poll():          # in the loop, never blocks
                log.info("%s/%s alive=%s", event.role, event.ident, event.alive)
        put_reliable(session, keys.learner_weights(run), payload)
"""

from __future__ import annotations

import contextlib
import enum
import json
import logging
import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, TypedDict

import typer
import zenoh

from common import keys
from common.credentials import Credentials, apply_credentials
from common.settings import flag

log = logging.getLogger(__name__)

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
MODES = ("client", "peer", "router")


@dataclass
class ZenohOptions:
    """How this process joins the Zenoh network; one block shared by every command."""

    mode: str | None = "client"
    """client (the default: talk through the local router), peer or router; None: as the config file says."""
    connect: list[str] = field(default_factory=lambda: [DEFAULT_CONNECT])
    """Endpoints to connect to, e.g. tcp/127.0.0.1:7447 (the local router); empty: as the config file says."""
    listen: list[str] = field(default_factory=list)
    """Endpoints to listen on (routers, peers); empty: as the config file says."""
    config_file: str | None = None
    """A Zenoh JSON5 config file loaded first; the other options override what it sets."""
    multicast_scouting: bool = False
    """Discover peers and routers by UDP multicast; off so that only the named endpoints are used."""
    link_lease_ms: int | None = None
    """transport/link/tx/lease: how soon a peer that vanished without closing its socket is declared gone (Zenoh's default 10 s)."""
    gossip: bool | None = None
    """scouting/gossip/enabled; False in tests so that loopback sessions learn of no one but who they name; None: Zenoh's default."""
    credentials: str | None = None
    """A credentials file (common/credentials.py): the user and password this session logs in with, and the run's CA for TLS links."""

    def __post_init__(self):
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"zenoh mode {self.mode!r} is not one of {MODES}")
        if self.link_lease_ms is not None and self.link_lease_ms <= 0:
            raise ValueError(f"link lease must be a positive number of milliseconds, got {self.link_lease_ms}")


# The shared block of Zenoh flags, for any typer command:
#     def command(..., connect: bus.ConnectOption = None, listen: bus.ListenOption = None,
#                 mode: bus.ModeOption = None, zenoh_config: bus.ZenohConfigOption = None):
#         options = bus.zenoh_options(connect, listen, mode, zenoh_config)
ConnectOption = Annotated[
    list[str] | None, typer.Option("--connect", help=f"Zenoh endpoint to connect to (repeatable); default {DEFAULT_CONNECT}, the local router.")
]
ListenOption = Annotated[list[str] | None, typer.Option("--listen", help="Zenoh endpoint to listen on (repeatable); peers and routers only.")]
ModeOption = Annotated[str | None, typer.Option("--zenoh-mode", help="Zenoh mode: client (default), peer or router.")]
ZenohConfigOption = Annotated[str | None, typer.Option("--zenoh-config", help="Zenoh JSON5 config file; the flags above override it.")]


class ZenohMode(enum.StrEnum):
    """The role of a Zenoh session."""

    client = "client"
    peer = "peer"
    router = "router"


@dataclass
class BusSettings:
    """How a command joins the bus, as its options and its config file's `[bus]` table say it.

    Every service's settings hold one (`settings.bus`); `options()` gives the `ZenohOptions`.
    """

    connect: list[str] = field(default_factory=list)
    """Zenoh endpoint to connect to (repeatable); none given: tcp/127.0.0.1:7447, the local router (or what --zenoh-config says)."""
    listen: list[str] = field(default_factory=list)
    """Zenoh endpoint to listen on (repeatable); peers and routers only."""
    mode: ZenohMode | None = field(default=None, metadata=flag("zenoh-mode"))
    """Zenoh mode: client (the default without --zenoh-config), peer or router."""
    zenoh_config: str | None = None
    """A Zenoh JSON5 config file loaded first; the options above override what it sets."""
    credentials: str | None = None
    """Credentials file to log in with (lfi credentials makes them; lfi up hands each service its own); none: only an --insecure router lets it in."""

    def options(self) -> ZenohOptions:
        return zenoh_options(self.connect, self.listen, self.mode.value if self.mode else None, self.zenoh_config, self.credentials)


def zenoh_options(
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    mode: str | None = None,
    zenoh_config: str | None = None,
    credentials: str | None = None,
) -> ZenohOptions:
    """`ZenohOptions` from CLI values, where None means "not given on the command line".

    Without a config file, what is not given takes `ZenohOptions`' defaults (a client
    of the router on tcp/127.0.0.1:7447); with one, it is left to the file. The
    `ConnectOption`, `ListenOption`, `ModeOption` and `ZenohConfigOption` annotations
    declare the matching typer flags.
    """
    if zenoh_config is None:
        return ZenohOptions(mode=mode or "client", connect=list(connect) if connect else [DEFAULT_CONNECT], listen=list(listen or []), credentials=credentials)
    return ZenohOptions(mode=mode, connect=list(connect or []), listen=list(listen or []), config_file=zenoh_config, credentials=credentials)


def zenoh_config(options: ZenohOptions) -> zenoh.Config:
    """The `zenoh.Config` for ``options``: the file if any, then each option written over it."""
    if options.config_file:
        path = Path(options.config_file)
        if not path.is_file():
            raise FileNotFoundError(f"zenoh config file {path} does not exist")
        conf = zenoh.Config.from_file(str(path))
    else:
        conf = zenoh.Config()

    def put(key: str, value) -> None:
        # insert_json5 takes JSON5 text, not Python values.
        conf.insert_json5(key, json.dumps(value))

    if options.mode is not None:
        put("mode", options.mode)
    if options.connect:
        put("connect/endpoints", list(options.connect))
    if options.listen:
        put("listen/endpoints", list(options.listen))
    put("scouting/multicast/enabled", bool(options.multicast_scouting))
    if options.gossip is not None:
        put("scouting/gossip/enabled", bool(options.gossip))
    if options.link_lease_ms is not None:
        put("transport/link/tx/lease", int(options.link_lease_ms))
    if options.credentials:
        apply_credentials(conf, Credentials.load(options.credentials))
    return conf


class BusUnreachable(ConnectionError):
    """No session could be opened: the router (or the peers) named are not there, or refused this session's credentials."""


@contextlib.contextmanager
def open_session(options: ZenohOptions | zenoh.Config) -> Iterator[zenoh.Session]:
    """A Zenoh session, closed on leaving the block however it is left.

    Closing undeclares everything the session declared, including callback
    subscribers, which would otherwise keep the interpreter from exiting.
    """
    conf = options if isinstance(options, zenoh.Config) else zenoh_config(options)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        endpoints = ", ".join(options.connect) if isinstance(options, ZenohOptions) and options.connect else "the configured endpoints"
        # A secured router closes a session without valid credentials at the handshake:
        # Zenoh reports that as no router reached, so say both.
        login = "with this --credentials file" if isinstance(options, ZenohOptions) and options.credentials else "without credentials (pass --credentials)"
        raise BusUnreachable(
            f"cannot reach a Zenoh router at {endpoints} (is `lfi router` running? a secured one lets no one in {login}): {str(e).split(' at ')[0].strip()}"
        ) from e
    try:
        yield session
    finally:
        session.close()


def put_reliable(session: zenoh.Session, key: str, payload: bytes, *, express: bool = False, priority: zenoh.Priority | None = None) -> None:
    """Put that waits for room in the send queue instead of dropping (segments, weights, verdicts).

    ``express=True`` sends at once rather than batching (verdicts: latency matters).
    """
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK, express=express, priority=priority)


SAFETY_PRIORITY = zenoh.Priority.REAL_TIME
"""The priority of verdicts and e-stops, and of nothing else: Zenoh queues each priority apart, so
no bulk message (segments, weights, frames) and no blocking put shares their queue."""


class _QoS(TypedDict):
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool


_SAFETY: _QoS = {"congestion_control": zenoh.CongestionControl.DROP, "priority": SAFETY_PRIORITY, "express": True}
"""How a safety message goes: its own priority, sent at once, never waiting (`put_safety`, `safety_publisher`)."""


def put_safety(session: zenoh.Session, key: str, payload: bytes) -> None:
    """Put a safety message (a verdict, an e-stop): its own priority, sent at once, never waiting.

    A subscriber that stops reading (a paused monitor) fills the router's queue towards it; a
    blocking put would then wait, and with it every other receiver of the key. This put drops
    instead, for the stalled receiver only. Losing one is covered where it matters: a lockstep
    actor re-sends its state when no verdict comes, a real-time vehicle's watchdog brakes."""
    session.put(key, payload, **_SAFETY)


def safety_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """`put_safety` on one key, declared once (the overseer's verdicts for one vehicle): Zenoh resolves
    the key and its route when it is declared rather than at every put (the router's CPU per message
    falls by a sixth)."""
    return session.declare_publisher(key, **_SAFETY)


STATE_PRIORITY = zenoh.Priority.INTERACTIVE_HIGH
"""The priority of the actors' states: above bulk data (segments, weights, frames), below the safety messages."""


def put_latest(session: zenoh.Session, key: str, payload: bytes, *, express: bool = False, priority: zenoh.Priority | None = None) -> None:
    """Put that never waits: under congestion Zenoh drops it (telemetry where only the
    newest matters - camera frames, the actors' states, which a lockstep actor sends again)."""
    session.put(key, payload, congestion_control=zenoh.CongestionControl.DROP, express=express, priority=priority)


def latest_publisher(session: zenoh.Session, key: str, *, express: bool = False, priority: zenoh.Priority | None = None) -> zenoh.Publisher:
    """`put_latest` on one key, declared once (an actor's states, put every step); see `safety_publisher`."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP, express=express, priority=priority)


# -- liveliness ---------------------------------------------------------------------------


class Mailbox:
    """A bounded queue that a Zenoh callback fills on Zenoh's own thread, setting ``wake`` as each item lands: a loop that
    serves several queryables and subscribers sleeps on one `threading.Event` until any of them has something (or its
    timeout passes) rather than polling their channels. Full, the callback blocks that Zenoh thread (back-pressure, as a
    FIFO channel does). Declare with ``session.declare_queryable(key, mailbox.handler, ...)``; take with `try_recv`::

        wake = threading.Event()
        box = Mailbox(wake, 64)
        queryable = session.declare_queryable(key, box.handler, complete=True)
        while running:
            wait(wake, 0.25)                      # the loop's only sleep
            while (query := box.try_recv()) is not None:
                with query: ...
    """

    def __init__(self, wake: threading.Event, capacity: int):
        self.wake = wake
        self._items: queue.Queue[Any] = queue.Queue(capacity)
        # indirect=False: called on the Zenoh thread that received it, no hand-off to a Python thread first.
        self.handler = zenoh.handlers.Callback(self._put, indirect=False)

    def _put(self, item: Any) -> None:
        self._items.put(item)
        self.wake.set()

    def put(self, item: Any) -> None:
        """Queue ``item`` as if it had arrived (a liveliness event, say); wakes the loop."""
        self._put(item)

    def try_recv(self) -> Any | None:
        """The oldest item waiting, or None; never blocks."""
        try:
            return self._items.get_nowait()
        except queue.Empty:
            return None


def wait(wake: threading.Event, timeout: float) -> bool:
    """Sleep until ``wake`` is set or ``timeout`` seconds pass, then clear it; True if it was set. Clear before the
    caller drains its mailboxes, so an item that lands while they are drained sets it again and the next wait returns at once."""
    woken = wake.wait(timeout) if timeout > 0 else wake.is_set()
    wake.clear()
    return woken


def declare_alive(session: zenoh.Session, run: str, role: str, ident: str) -> zenoh.LivelinessToken:
    """This process's liveliness token at ``lfi/<run>/alive/<role>/<id>``; it lives as long as the session (or `undeclare`)."""
    return session.liveliness().declare_token(keys.alive(run, role, ident))


@dataclass(frozen=True)
class AliveEvent:
    """A process of the run came up (``alive``) or went away: closed, crashed, or its link lease ran out."""

    role: str
    ident: str
    alive: bool
    key: str


AliveSink = Callable[[AliveEvent], object] | queue.Queue | zenoh.handlers.FifoChannel | zenoh.handlers.RingChannel


class AliveWatch:
    """Liveliness changes under ``lfi/<run>/alive/**`` (``role``: that role's tokens only), tokens already present included.

    Made by `watch_alive`. With a channel (the default: a FIFO of 1024), the loop calls
    `poll` to take the events that arrived; with a callable or a `queue.Queue`, each
    event is handed over on a Zenoh thread as it arrives (the callable must only
    enqueue). `close` (or leaving the ``with`` block) undeclares the subscriber.
    """

    def __init__(self, session: zenoh.Session, run: str, sink: AliveSink | None = None, role: str | None = None):
        self.run = run
        self.key = keys.all_alive(run, role)
        self._callback: Callable[[AliveEvent], object] | None = None
        handler: Callable[[zenoh.Sample], None] | zenoh.handlers.FifoChannel | zenoh.handlers.RingChannel
        if sink is None:
            handler = zenoh.handlers.FifoChannel(1024)
        elif isinstance(sink, (zenoh.handlers.FifoChannel, zenoh.handlers.RingChannel)):
            handler = sink
        else:
            self._callback = sink.put_nowait if isinstance(sink, queue.Queue) else sink
            handler = self._on_sample
        # history=True: the tokens that exist now arrive first, on the same ordered stream
        # as later changes, so a token that dies just after we look cannot be reported
        # alive after its DELETE (a separate liveliness().get could answer out of order).
        self._sub: zenoh.Subscriber[Any] = session.liveliness().declare_subscriber(self.key, handler, history=True)

    def _event(self, sample: zenoh.Sample) -> AliveEvent | None:
        key = str(sample.key_expr)
        try:
            role, ident = keys.parse_alive(self.run, key)
        except keys.KeyNameError:
            log.warning("ignoring liveliness token %r: not <role>/<id> under %s", key, self.key)
            return None
        return AliveEvent(role=role, ident=ident, alive=sample.kind == zenoh.SampleKind.PUT, key=key)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: an exception here would only be printed by Zenoh.
        try:
            event = self._event(sample)
            if event is not None and self._callback is not None:
                self._callback(event)
        except Exception:
            log.exception("liveliness sink failed on %s", sample.key_expr)

    def poll(self, limit: int | None = None) -> list[AliveEvent]:
        """The events received since the last poll (channel sinks only); never blocks."""
        if self._callback is not None:
            raise RuntimeError("poll() reads the watch's channel; this watch hands events to its sink instead")
        events: list[AliveEvent] = []
        while limit is None or len(events) < limit:
            sample = self._sub.try_recv()
            if sample is None:
                break
            event = self._event(sample)
            if event is not None:
                events.append(event)
        return events

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):  # already undeclared, or the session closed first
            self._sub.undeclare()

    def __enter__(self) -> AliveWatch:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def watch_alive(session: zenoh.Session, run: str, sink: AliveSink | None = None, role: str | None = None) -> AliveWatch:
    """Watch the run's liveliness tokens: a PUT event for each present and new one, a DELETE when one goes.

    ``sink``: None (poll the returned watch), a `zenoh.handlers.FifoChannel` or
    `RingChannel` (likewise), a `queue.Queue` or a callable taking an `AliveEvent`.
    ``role``: only that role's tokens (all a secured bus lets an actor follow is the overseers', `common.acl`).
    """
    return AliveWatch(session, run, sink, role)
