"""The truck's brake after a fault, measured: a real truck-backend actor, its servo controller a pseudo-terminal.

Imported as ``fault_helpers`` (tests/conftest.py puts tests/ on sys.path) by
tests/test_truck_brake.py and tools/fault_figures.py. `BrakeBench` runs a truck run on
a real router (learner, overseer, and `lfi actor --backend truck` whose controller is a
`PtyController` and whose camera replays frames); the truck joins the router through a
`LinkCut`, a TCP relay that can stop carrying bytes either way without closing its
sockets (a cable pulled, a radio out of range: nobody is told). Each trial waits until
the truck cruises, makes one fault happen, and times the first brake line on the
controller from that moment, then undoes the fault and waits for the truck to drive
again::

    with BrakeBench(tmp_path) as bench:
        ms = bench.trial("link")             # the brake's latency after the link dropped, ms
"""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import selectors
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from cluster_helpers import Cluster
from common import keys
from common.bus import STATE_PRIORITY, declare_alive, open_session, put_latest, put_reliable, put_safety
from common.codec import decode_metrics, decode_verdict, encode_state, encode_verdict
from common.driving import Features, Verdict
from services.lab.launcher import cluster
from test_truck_cluster import BRAKE, CENTRE, CRUISE, TRUCK_TOML, PtyController, truck_learner_args
from zenoh_helpers import RouterThread, free_port

ROOT = Path(__file__).resolve().parent.parent
"""This checkout: the code the helpers run (pass another tree for a baseline)."""
WATCHDOG_S = 0.2
"""The truck's watchdog as deployed (services/actor/truck_settings.py)."""
CAUSES = ("overseer", "link", "pause")
"""The overseer dies (kill -9), the truck's link drops, the overseer's process pauses (SIGSTOP: alive, silent)."""


class LinkCut:
    """A TCP relay from a local port to ``target``; `cut` stops carrying bytes (both ways, sockets kept open), `mend` resumes."""

    def __init__(self, target_port: int):
        self.target_port, self.port = target_port, free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self._carrying = threading.Event()
        self._carrying.set()
        self._stop = threading.Event()
        self._listener = socket.create_server(("127.0.0.1", self.port))
        self._threads = [threading.Thread(target=self._accept, daemon=True)]
        self._threads[0].start()

    def cut(self) -> None:
        self._carrying.clear()

    def mend(self) -> None:
        self._carrying.set()

    def _accept(self) -> None:
        self._listener.settimeout(0.1)
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:  # closed
                return
            upstream = socket.create_connection(("127.0.0.1", self.target_port))
            thread = threading.Thread(target=self._pump, args=(client, upstream), daemon=True)
            thread.start()
            self._threads.append(thread)

    def _pump(self, a: socket.socket, b: socket.socket) -> None:
        peer = {a: b, b: a}
        with selectors.DefaultSelector() as sel, a, b:
            for s in (a, b):
                sel.register(s, selectors.EVENT_READ)
            while not self._stop.is_set():
                if not self._carrying.wait(0.05):
                    continue  # cut: read nothing, so nothing goes through (the kernel's buffers fill)
                for key, _ in sel.select(0.05):
                    data = key.fileobj.recv(65536)  # type: ignore[union-attr]
                    if not data:
                        return
                    peer[key.fileobj].sendall(data)  # type: ignore[index]

    def close(self) -> None:
        self._stop.set()
        self._listener.close()
        for thread in self._threads:
            thread.join(2)


class BrakeBench:
    """See the module docstring. ``tmp``: where the run, its logs and the truck's settings go."""

    def __init__(self, tmp: Path, run: str = "brake"):
        self.tmp, self.run = Path(tmp), run
        self.controller = PtyController()
        self.cluster = Cluster(self.tmp, run)
        self.link: LinkCut | None = None
        self.overseers = 0
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> BrakeBench:
        self._stack.callback(self.controller.close)
        np.save(self.tmp / "frames.npy", np.random.default_rng(0).integers(0, 256, (6, 48, 64, 3), dtype=np.uint8))
        settings = self.tmp / "truck.toml"
        settings.write_text(TRUCK_TOML.format(watchdog=WATCHDOG_S, port=self.controller.port, centre=CENTRE, cruise=CRUISE, brake=BRAKE))
        c = self._stack.enter_context(self.cluster)
        self.link = LinkCut(c.router.port)
        self._stack.callback(self.link.close)
        # The expert demonstrates for an hour: the truck cruises whenever it is let.
        c.start("learner", "learner", *truck_learner_args("truck", 1, 1.0, 60.0))
        self._start_overseer()
        assert c.secrets is not None
        truck = [
            "actor",
            "--run",
            self.run,
            "--connect",
            self.link.endpoint,
            "--runs-dir",
            str(c.runs_dir),
            "--credentials",
            str(c.secrets.credentials_file("truck-0")),
        ]
        cluster.Cluster.start(c, "truck", *truck, "--id", "truck-0", "--backend", "truck", "--settings", str(settings), "--policy", "subgoal")
        c.wait_for_log("truck", r"iteration 0: demonstrate for", 120)
        return self

    def __exit__(self, *exc) -> None:
        self._stack.close()

    def trial(self, cause: str) -> float:
        """One fault of ``cause`` (`CAUSES`): ms from the fault to the first brake line; the fault is undone after."""
        self.wait_cruising()
        at = self._fault(cause)
        try:
            braked = self._first_brake(at, timeout=5.0)
        finally:
            self._undo(cause)
        return 1e3 * (braked - at)

    def paused_subscriber(self, seconds: float, flood_bytes: int = 256 * 1024) -> tuple[int, int]:
        """A monitor paused (SIGSTOP) for ``seconds`` while a flood on a key it subscribes to fills its link:
        (brake lines, cruise lines) on the controller meanwhile. Verdicts must get through regardless."""
        c = self.cluster
        if "monitor" not in c.services:
            c.start("monitor", "monitor", "--runs-dir", str(c.runs_dir))
            c.wait_for_log("monitor", r"monitoring lfi/", 60)
        self.wait_cruising()
        # A stolen actor's credentials (car-9): a key of its own the monitor subscribes to, as every camera's.
        key, junk = keys.actor_camera(self.run, "car-9"), bytes(flood_bytes)
        with open_session(c.router.client_options("car-9")) as flooder:
            c.procs["monitor"].send_signal(signal.SIGSTOP)
            at = time.monotonic()
            try:
                while time.monotonic() < at + seconds:
                    put_latest(flooder, key, junk)
                    time.sleep(0.01)
            finally:
                c.procs["monitor"].send_signal(signal.SIGCONT)
        lines = [throttle for t, _, throttle in self.controller.throttle_after(at) if t < at + seconds]
        return lines.count(BRAKE), lines.count(CRUISE)

    def wait_cruising(self, lines: int = 3, timeout: float = 60.0) -> None:
        """Until the controller has had ``lines`` cruise lines in a row (the truck drives again)."""
        deadline = time.monotonic() + timeout
        since = time.monotonic()
        while time.monotonic() < deadline:
            tail = self.controller.throttle_after(since)[-lines:]
            if len(tail) == lines and all(t == CRUISE for _, _, t in tail):
                return
            time.sleep(0.02)
        raise AssertionError(f"the truck does not drive again:\n{self.cluster.log('truck')[-3000:]}")

    def _fault(self, cause: str) -> float:
        c = self.cluster
        if cause == "overseer":
            at = time.monotonic()
            c.kill(self._overseer, signal.SIGKILL)
            return at
        if cause == "link":
            assert self.link is not None
            at = time.monotonic()
            self.link.cut()
            return at
        if cause == "pause":
            at = time.monotonic()
            c.procs[self._overseer].send_signal(signal.SIGSTOP)
            return at
        raise ValueError(f"cause {cause!r} is not one of {CAUSES}")

    def _undo(self, cause: str) -> None:
        if cause == "overseer":
            self._start_overseer()
        elif cause == "link":
            assert self.link is not None
            self.link.mend()
        else:
            self.cluster.procs[self._overseer].send_signal(signal.SIGCONT)

    def _first_brake(self, after: float, timeout: float) -> float:
        deadline = after + timeout
        while time.monotonic() < deadline:
            for at, steer, throttle in self.controller.throttle_after(after):
                if (steer, throttle) == (CENTRE, BRAKE):
                    return at
            time.sleep(0.002)
        raise AssertionError(f"no brake within {timeout} s:\n{self.cluster.log('truck')[-3000:]}")

    @property
    def _overseer(self) -> str:
        return f"overseer-{self.overseers}"

    def _start_overseer(self) -> None:
        self.overseers += 1
        self.cluster.start(self._overseer, "overseer", "--profile", "truck")


# -- floods ------------------------------------------------------------------------------------

BASE = Features(
    step=0, sim_time=0.0, distance=0.0, speed=20.0, command=0, lateral_offset=0.0, heading_error=0.0,
    lane_width=4.0, corridor_lo=-2.0, corridor_hi=2.0, curvature=0.0, gap=200.0, ttc=100.0,
    clear_left=10.0, clear_right=10.0, on_road=True, crashed=False, x=0.0, y=0.0, heading=0.0,
    yaw_rate=0.0, target_speed=20.0, max_steering=0.25, wheelbase_half=2.5,
)  # fmt: skip


def state(actor_id: str, step: int, episode: int = 0) -> bytes:
    """A valid state of ``actor_id`` at ``step`` (a car driving straight down its lane)."""
    f = dataclasses.replace(BASE, step=step, sim_time=0.2 * step, distance=4.0 * step, x=4.0 * step)
    return encode_state(actor_id, episode, f, {}, policy_version=0, driver=0)


def flood(session, run: str, states: int, ids: int, prefix: str = "forged") -> float:
    """Put ``states`` valid states round-robin under ``ids`` made-up actor ids (no liveliness token); seconds it took."""
    start = time.monotonic()
    for n in range(states):
        i = n % ids
        ident = f"{prefix}-{i}"
        session.put(keys.actor_state(run, ident), state(ident, n // ids), congestion_control=zenoh.CongestionControl.BLOCK)
    return time.monotonic() - start


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid``, MB (0 once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except FileNotFoundError:
        pass
    return 0.0


class Sampler:
    """Samples the resident memory of some processes every ``every_s`` in a thread: (t, {name: MB}) rows."""

    def __init__(self, pids: dict[str, int], every_s: float = 0.2):
        self.pids, self.every_s = pids, every_s
        self.rows: list[tuple[float, dict[str, float]]] = []
        self.t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self.rows.append((time.monotonic() - self.t0, {name: rss_mb(pid) for name, pid in self.pids.items()}))

    def __enter__(self) -> Sampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2)

    def peak(self, name: str) -> float:
        return max(row[name] for _, row in self.rows)


def memory_under_flood(tree: Path, out: Path, states: int = 100_000, ids: int = 1_000, settle_s: float = 8.0) -> dict:
    """An overseer and a monitor of the code in ``tree`` (this checkout, or another for a baseline) under ``states``
    forged states from ``ids`` made-up ids: their memory sampled throughout, the recording's size, the monitor's log."""
    run = "flood"
    with RouterThread() as router, cluster.Cluster(run, out / "logs", command=[sys.executable, "-m", "services.cli"], cwd=tree) as c:
        common = ("--run", run, "--connect", router.endpoint)
        c.start("overseer", "overseer", *common, token=("overseer", "sim"))
        c.start("monitor", "monitor", *common, "--runs-dir", str(out), token=("monitor", "main"))
        c.join(router.client_options())
        c.wait_on_bus(["overseer", "monitor"], timeout=120)
        pids = {"overseer": c.procs["overseer"].pid, "monitor": c.procs["monitor"].pid}
        kept: list[int] = []  # the overseer's count of actors it keeps state for, as it publishes it

        def on_metrics(sample) -> None:
            with contextlib.suppress(Exception):  # a baseline's overseer may not publish the count
                kept.append(int(decode_metrics(sample.payload.to_bytes()).values["overseer/actors"]))

        with Sampler(pids) as sampler, open_session(router.client_options()) as forger:
            sub = forger.declare_subscriber(keys.metrics(run, "overseer", "sim"), on_metrics)
            time.sleep(1.0)
            flood_s = flood(forger, run, states, ids)
            time.sleep(settle_s)
            sub.undeclare()
        c.stop(["monitor"])
        monitor_log = c.log("monitor")
    rrd = out / run / "monitor.rrd"
    size = rrd.stat().st_size / 1e6 if rrd.exists() else 0.0
    return {"rows": sampler.rows, "flood_s": flood_s, "rrd_mb": size, "monitor_log": monitor_log, "overseer_kept": kept}


def verdict_latency_under_flood(tree: Path, out: Path, forged: int = 20_000, ids: int = 1_000, tries: int = 3) -> dict:
    """Round trips (ms) of a real actor's state to its verdict through an overseer of the code in ``tree``: alone,
    and each time right after ``forged`` states under ``ids`` made-up ids were put."""
    run = "flood"
    with RouterThread() as router, cluster.Cluster(run, out / "logs", command=[sys.executable, "-m", "services.cli"], cwd=tree) as c:
        c.start("overseer", "overseer", "--run", run, "--connect", router.endpoint)
        with open_session(router.client_options()) as actor, open_session(router.client_options()) as forger:
            token = declare_alive(actor, run, "actor", "car-0")
            arrived: queue.Queue = queue.Queue()
            sub = actor.declare_subscriber(
                keys.overseer_command(run, "car-0"), lambda s: arrived.put((time.perf_counter(), decode_verdict(s.payload.to_bytes())[1]))
            )
            step = 0

            def round_trip(timeout: float) -> float | None:
                nonlocal step
                step += 1
                sent = time.perf_counter()
                put_latest(actor, keys.actor_state(run, "car-0"), state("car-0", step), express=True, priority=STATE_PRIORITY)
                while (left := sent + timeout - time.perf_counter()) > 0:
                    try:
                        at, verdict = arrived.get(timeout=left)
                    except queue.Empty:
                        break
                    if verdict.step == step:
                        return 1e3 * (at - sent)
                return None

            deadline = time.monotonic() + 120
            while round_trip(0.5) is None:  # the overseer is up and the route is there
                assert time.monotonic() < deadline and c.procs["overseer"].poll() is None, c.log("overseer")[-2000:]
            time.sleep(1.0)
            alone = [round_trip(5.0) for _ in range(20)]
            flooded = []
            for i in range(tries):
                flood(forger, run, forged, ids, prefix=f"forged{i}")
                flooded.append(round_trip(30.0))
                time.sleep(3.0)
            sub.undeclare()
            token.undeclare()
    return {"alone_ms": alone, "flooded_ms": flooded}


def publish_stall(out: Path, puts: int = 100, every_s: float = 0.01) -> dict:
    """A monitor paused (SIGSTOP) while a flood fills its link: how long each verdict put takes and when a healthy
    subscriber gets it, ms, for the verdicts' put (`put_safety`) and, after, for a blocking put (the put verdicts had before)."""
    run = "stall"
    key = keys.overseer_command(run, "car-0")
    out_ms: dict = {}
    with RouterThread() as router, cluster.Cluster(run, out / "logs", command=[sys.executable, "-m", "services.cli"]) as c:
        c.start("monitor", "monitor", "--run", run, "--connect", router.endpoint, "--runs-dir", str(out), token=("monitor", "main"))
        c.join(router.client_options())
        c.wait_on_bus(["monitor"], timeout=120)
        with open_session(router.client_options()) as overseer, open_session(router.client_options()) as truck:
            arrived: dict[int, float] = {}
            sub = truck.declare_subscriber(key, lambda s: arrived.setdefault(decode_verdict(s.payload.to_bytes())[1].step, time.perf_counter()))
            time.sleep(1.0)
            c.procs["monitor"].send_signal(signal.SIGSTOP)
            try:
                junk = bytes(256 * 1024)
                for _ in range(400):  # fill the monitor's link: its socket, then the router's queue towards it
                    put_latest(overseer, keys.actor_camera(run, "flood"), junk)
                for name, put in (("safety", put_safety), ("blocking", lambda s, k, p: put_reliable(s, k, p, express=True))):
                    base = len(out_ms) * puts
                    puts_ms, sent = [], {}
                    for i in range(puts):
                        payload = encode_verdict("car-0", Verdict(0, base + i, False, False, None))
                        sent[base + i] = t = time.perf_counter()
                        put(overseer, key, payload)
                        puts_ms.append(1e3 * (time.perf_counter() - t))
                        put_latest(overseer, keys.actor_camera(run, "flood"), junk)  # keep it full
                        time.sleep(every_s)
                    time.sleep(1.0)
                    delivered = [1e3 * (arrived[s] - t) for s, t in sent.items() if s in arrived]
                    out_ms[name] = {"put_ms": puts_ms, "delivered_ms": delivered, "lost": puts - len(delivered)}
            finally:
                c.procs["monitor"].send_signal(signal.SIGCONT)
            sub.undeclare()
    return out_ms
