"""The overseer's `StateInbox` (pure logic) and its service on a real loopback router: the newest state per actor,
live actors first, bounded; a state sent again is answered with the same verdict; a vehicle with a watchdog gets heartbeats."""

from __future__ import annotations

import dataclasses
import queue
import threading
import time

import pytest
import zenoh

from common import keys
from common.bus import SAFETY_PRIORITY, declare_alive, open_session, put_latest
from common.codec import decode_verdict, encode_state
from common.roster import RosterSettings
from fault_helpers import BASE
from services.overseer.inbox import StateInbox
from services.overseer.service import OverseerService
from zenoh_helpers import RouterThread, wait_until

RUN = "inbox"


def test_the_newest_state_per_id_waits_in_its_place_and_preferred_ids_go_first():
    box = StateInbox(capacity=3)
    for ident, item in [("a", 1), ("b", 1), ("a", 2), ("c", 1)]:
        box.offer(ident, item)
    assert box.counters.superseded == 1 and len(box) == 3
    box.prefer("c", True)  # its token came: served before the others
    assert [box.take(0) for _ in range(4)] == [("c", 1), ("a", 2), ("b", 1), None]
    for i in range(5):  # the line of ids without a token is bounded: the oldest go
        box.offer(f"x{i}", i)
    box.offer("c", 9)
    assert box.counters.dropped == 2 and [box.take(0) for _ in range(5)] == [("c", 9), ("x2", 2), ("x3", 3), ("x4", 4), None]
    box.offer("c", 10)
    box.discard("c")
    assert box.take(0) is None and box.counters.offered == 11
    with pytest.raises(ValueError):
        StateInbox(capacity=0)


def test_take_waits_for_the_first_state():
    box = StateInbox()
    threading.Timer(0.1, box.offer, args=("a", 1)).start()
    start = time.monotonic()
    assert box.take(timeout=2.0) == ("a", 1) and 0.05 < time.monotonic() - start < 1.5


def state(actor: str, step: int, **extra) -> bytes:
    return encode_state(actor, 0, dataclasses.replace(BASE, step=step, sim_time=0.2 * step), extra, policy_version=0, driver=0)


@pytest.fixture
def overseer():
    """An `OverseerService` on a loopback router in a thread; yields (the service, a client session, its verdicts)."""
    with RouterThread() as router, open_session(router.client_options()) as mine, open_session(router.client_options()) as client:
        service = OverseerService(mine, RUN, roster=RosterSettings(max_actors=4), heartbeat_s=0.05)
        got: queue.Queue = queue.Queue()
        sub = client.declare_subscriber(keys.overseer_command(RUN, "truck-0"), lambda s: got.put((time.monotonic(), decode_verdict(s.payload.to_bytes())[1])))
        stop = threading.Event()
        thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
        thread.start()
        try:
            yield service, client, got
        finally:
            stop.set()
            thread.join(5)
            sub.undeclare()


def first(got: queue.Queue, step: int, timeout: float = 5.0):
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        at, verdict = got.get(timeout=left)
        if verdict.step == step:
            return at, verdict
    raise AssertionError(f"no verdict for step {step}")


def test_a_state_sent_again_gets_the_same_verdict_and_a_watchdog_gets_heartbeats_while_states_come(overseer):
    service, client, got = overseer
    token = declare_alive(client, RUN, "actor", "truck-0")
    key = keys.actor_state(RUN, "truck-0")
    assert wait_until(lambda: (put_latest(client, key, state("truck-0", 1)), got.qsize())[1] >= 1, timeout=10)  # routed both ways
    time.sleep(0.3)
    _, v1 = first(got, 1)
    while not got.empty():
        got.get()
    resent = service.counters.resent
    put_latest(client, key, state("truck-0", 1))  # sent again: the verdict was lost, say
    _, again = first(got, 1)
    assert (again.episode, again.step, again.takeover) == (v1.episode, v1.step, v1.takeover)
    assert wait_until(lambda: service.counters.resent == resent + 1) and service.counters.verdicts == 1  # not judged twice
    assert wait_until(lambda: got.qsize() > 0, timeout=0.5) is False  # no watchdog said: no heartbeats
    for step in (2, 3):  # a vehicle with a watchdog: its states say so
        put_latest(client, key, state("truck-0", step, watchdog_s=0.25))
        time.sleep(0.2)
    arrivals = []
    start = time.monotonic()
    while time.monotonic() < start + 0.6:
        at, verdict = got.get(timeout=1.0)
        arrivals.append((at, verdict.step))
    beats = [at for at, step in arrivals if step == 3]
    gaps = [b - a for a, b in zip(beats, beats[1:])]
    assert len(beats) >= 8 and max(gaps) < 0.2, gaps  # every 0.05 s (a loaded machine: up to 0.16), well inside its 0.25 s watchdog
    time.sleep(1.5)  # no state for more than a second: the heartbeats stop, and the truck's watchdog brakes
    while not got.empty():
        got.get()
    assert wait_until(lambda: got.qsize() > 0, timeout=0.5) is False
    token.undeclare()
    assert wait_until(lambda: "truck-0" not in service.roster, timeout=5) and service.counters.heartbeats >= 8


def test_each_live_actor_has_one_verdict_publisher_with_the_safety_qos_until_it_is_forgotten(overseer):
    """Verdicts go out through a publisher per actor (declared once: Zenoh resolves the key and route once),
    with the safety messages' priority and congestion control; an actor whose token goes takes its publisher with it."""
    service, client, got = overseer
    tokens = {a: declare_alive(client, RUN, "actor", a) for a in ("truck-0", "truck-1", "truck-2")}
    for a in tokens:
        assert wait_until(lambda a=a: (put_latest(client, keys.actor_state(RUN, a), state(a, 1)), a in service._publishers)[1], timeout=10)
    for step in range(2, 12):  # many verdicts each, still one publisher each
        for a in tokens:
            put_latest(client, keys.actor_state(RUN, a), state(a, step))
        time.sleep(0.02)
    assert wait_until(lambda: service.counters.verdicts >= 3 * 11 - 3, timeout=10) and len(service._publishers) == 3
    publisher = service._publishers["truck-0"]
    assert (publisher.priority, publisher.congestion_control) == (SAFETY_PRIORITY, zenoh.CongestionControl.DROP)
    assert str(publisher.key_expr) == keys.overseer_command(RUN, "truck-0")
    assert first(got, 11)[1].step == 11  # what truck-0's subscriber heard came through it
    for a in ("truck-1", "truck-2"):
        tokens.pop(a).undeclare()
    assert wait_until(lambda: set(service._publishers) == {"truck-0"}, timeout=10)
