"""`lfi bench --only rtt`: one verdict round trip traced at each hand-off, over a real router, in real processes.

An actor's `BusOverseerLink` (this process) puts a state every ``period_s`` and waits
for its verdict; a real `OverseerService` runs in a child process with its own session.
Every stamp is `time.perf_counter()` (CLOCK_MONOTONIC, one clock for every process of
the host), taken at::

    sent       the actor's put of the state
    offered    the state in the overseer's Zenoh callback (router and Zenoh's threads behind it)
    taken      the overseer's loop takes it from its inbox (a thread hand-off)
               (the stamping decodes the state once more, for its step, after this stamp: ~20 µs of the next leg)
    judged     the state decoded and judged, the verdict encoded
    put        the verdict's put returned (the actor may have it before: arrived - put < 0)
    arrived    the verdict in the actor's Zenoh callback (router and Zenoh's threads behind it)
    returned   `receive` returns it to the actor's loop (a thread hand-off)

The overseer's stamps come back on its stdout, one JSON line per state, keyed by step;
`breakdown` joins them and gives p50/p99 of each leg (pure, tested).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import cast

from common import latency
from common.driving import Features

ROOT = Path(__file__).resolve().parents[3]
LEGS = (("sent", "offered"), ("offered", "taken"), ("taken", "judged"), ("judged", "put"), ("put", "arrived"), ("arrived", "returned"))
"""The legs of a round trip, in order, each between two stamps."""
LABELS = {
    ("sent", "offered"): "state: put -> overseer's callback",
    ("offered", "taken"): "overseer: callback -> its loop",
    ("taken", "judged"): "overseer: decode, judge, encode",
    ("judged", "put"): "overseer: the verdict's put returns",
    ("put", "arrived"): "verdict: put -> actor's callback",
    ("arrived", "returned"): "actor: callback -> its loop",
}

CRUISING = Features(
    step=0, sim_time=0.0, distance=0.0, speed=10.0, command=0, lateral_offset=0.0, heading_error=0.0, lane_width=4.0,
    corridor_lo=-2.0, corridor_hi=2.0, curvature=0.0, gap=200.0, ttc=100.0, clear_left=10.0, clear_right=10.0, on_road=True,
    crashed=False, x=0.0, y=0.0, heading=0.0, yaw_rate=0.0, target_speed=10.0, max_steering=0.785, wheelbase_half=2.5,
)  # fmt: skip
"""A car in the middle of its lane on a straight road, nothing near: every step the overseer judges it safe."""


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def breakdown(actor: dict[int, dict[str, float]], overseer: dict[int, dict[str, float]]) -> dict:
    """p50/p99 ms of each leg and of the whole (sent -> returned) over the steps both sides stamped."""
    steps = sorted(set(actor) & set(overseer))
    joined = [actor[s] | overseer[s] for s in steps]
    out: dict = {"steps": len(joined)}
    for a, b in (*LEGS, ("sent", "returned")):
        ms = [1e3 * (j[b] - j[a]) for j in joined]
        out[f"{a}-{b}"] = {"p50": latency.percentile(ms, 0.5), "p99": latency.percentile(ms, 0.99)} if ms else {"p50": 0.0, "p99": 0.0}
    return out


def overseer_probe(endpoint: str, run: str) -> None:
    """The child: a real `OverseerService`, its inbox's offer, its loop's take and its verdict's put stamped."""
    import zenoh

    from common.bus import ZenohOptions, open_session
    from common.codec import decode_state
    from services.overseer import service as overseer_service
    from services.overseer.inbox import StateInbox

    stamps: dict[int, dict[str, float]] = {}
    offered: dict[str, float] = {}
    offer, take = StateInbox.offer, StateInbox.take

    def stamped_offer(inbox, ident, item):
        offered[ident] = time.perf_counter()
        offer(inbox, ident, item)

    def stamped_take(inbox, timeout):
        item = take(inbox, timeout)
        if item is not None:
            taken = time.perf_counter()
            step = decode_state(cast(zenoh.Sample, item[1]).payload.to_bytes()).features.step  # the stamps' key (not counted)
            stamps[step] = {"offered": offered.get(item[0], float("nan")), "taken": taken}
            current[0] = step
        return item

    current = [-1]
    StateInbox.offer, StateInbox.take = stamped_offer, stamped_take  # type: ignore[method-assign]
    put = overseer_service.OverseerService._put

    def stamped_put(service, actor_id, payload):
        put(service, actor_id, payload)
        if current[0] in stamps:
            stamps[current[0]]["put"] = time.perf_counter()

    overseer_service.OverseerService._put = stamped_put  # type: ignore[method-assign]
    encode_verdict = overseer_service.encode_verdict

    def stamped_encode(actor_id, verdict):
        payload = encode_verdict(actor_id, verdict)
        if current[0] in stamps:
            stamps[current[0]]["judged"] = time.perf_counter()
        return payload

    overseer_service.encode_verdict = stamped_encode
    stop = threading.Event()
    with open_session(ZenohOptions(connect=[endpoint], gossip=False)) as session:
        service = overseer_service.OverseerService(session, run)
        runner = threading.Thread(target=service.run, args=(stop,), daemon=True)
        runner.start()
        print("ready", flush=True)
        sys.stdin.readline()  # the parent is done
        stop.set()
        runner.join(10)
    print(json.dumps({str(k): v for k, v in stamps.items()}), flush=True)


def trace(steps: int = 400, period_s: float = 0.02) -> dict:
    """``steps`` round trips, one every ``period_s`` (an actor's pace), traced; `breakdown` of them (the first 20 left out: warm-up)."""
    from common.bus import ZenohOptions, open_session
    from services.actor.service import BusOverseerLink
    from services.router import run_router

    run = "rtt"
    endpoint, stop, ready = f"tcp/127.0.0.1:{_free_port()}", threading.Event(), threading.Event()
    router = threading.Thread(target=run_router, args=([endpoint], None, stop), kwargs={"ready": ready, "secrets": None}, daemon=True)
    router.start()
    ready.wait(10)
    child = subprocess.Popen(
        [sys.executable, "-c", f"from services.lab.proofs.rtt_trace import overseer_probe; overseer_probe({endpoint!r}, {run!r})"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    actor: dict[int, dict[str, float]] = {}
    try:
        assert child.stdout is not None and child.stdin is not None and child.stdout.readline().strip() == "ready"
        with open_session(ZenohOptions(connect=[endpoint], gossip=False)) as session:
            link = BusOverseerLink(session, run, "car-0", threading.Event())
            time.sleep(1.0)  # the overseer's subscriber and the actor's reach the router
            for step in range(steps):
                features = dataclasses.replace(CRUISING, step=step, sim_time=0.2 * step, distance=2.0 * step, x=2.0 * step)
                link.send(0, features)
                sent = link._sent_at[step]  # stamped just before the put
                link.receive(0, step)
                actor[step] = {"sent": sent, "arrived": sent + link.round_trips[-1], "returned": time.perf_counter()}
                time.sleep(max(0.0, period_s - (time.perf_counter() - sent)))
        child.stdin.write("done\n")
        child.stdin.flush()
        out, _ = child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
        stop.set()
        router.join(10)
    overseer = {int(k): v for k, v in json.loads(out.strip().splitlines()[-1]).items()}
    return breakdown({k: v for k, v in actor.items() if k >= 20}, overseer)
