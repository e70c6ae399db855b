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
import selectors
import signal
import socket
import threading
import time
from pathlib import Path

import numpy as np

from cluster_helpers import Cluster
from common.bus import open_session, put_latest
from services.lab import cluster
from test_truck_cluster import BRAKE, CENTRE, CRUISE, TRUCK_TOML, PtyController, truck_learner_args
from zenoh_helpers import free_port

WATCHDOG_S = 0.25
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
        truck = ["actor", "--run", self.run, "--connect", self.link.endpoint, "--runs-dir", str(c.runs_dir)]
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
        key, junk = f"lfi/{self.run}/actor/flood/camera", bytes(flood_bytes)
        with open_session(c.router.client_options()) as flooder:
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
