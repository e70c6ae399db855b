"""`Cluster`: the services of a run as child processes, started, seen on the bus, watched and stopped.

One class for every launcher: `lfi up`, `lfi bench` and the tests. Each service is an
``lfi <command>`` subprocess logging to ``<logs>/<name>.log``. `join` opens the
launcher's own Zenoh session (retried until the router answers) and follows the run's
liveliness tokens (``lfi/<run>/alive/<role>/<id>``), so `wait_on_bus` knows when a
service is really there rather than merely started. `exited` reports the services
that ended since it was last asked, and `died` says so in a line with the tail of the
log. `close` (or leaving the ``with`` block) stops every process it started, and only
those: TERM to all at once, then KILL for any still running after the grace period::

    with Cluster("r1", Path("runs/r1/logs")) as c:
        c.start("router", "router", "--listen", "tcp/127.0.0.1:7447", "--secrets", "runs/r1/secrets")
        c.join(ZenohOptions(connect=["tcp/127.0.0.1:7447"], credentials="runs/r1/secrets/users/monitor.json"), router="router")
        c.start("learner", "learner", "--run", "r1", ..., token=("learner", "main"))
        c.wait_on_bus(["learner"], timeout=120)
        while not c.exited(): ...
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common import keys
from common.bus import AliveEvent, BusUnreachable, ZenohOptions, open_session, watch_alive
from common.process import launcher_environment

log = logging.getLogger(__name__)


def lfi_command() -> list[str]:
    """How to run ``lfi``: the console script beside this interpreter (what a person would type), else ``python -m services.cli``."""
    script = Path(sys.executable).with_name("lfi")
    return [str(script)] if script.exists() else [sys.executable, "-m", "services.cli"]


def child_environment() -> dict[str, str]:
    """The launcher's environment for a service: unbuffered output (logs are read while it runs),
    without SDL_VIDEODRIVER, under which pygame ("dummy") renders highway-env's frames all black,
    and this launcher's pid, which the service must not outlive (`common.process.die_with_launcher`)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop("SDL_VIDEODRIVER", None)
    return launcher_environment(env)  # and it ends when this launcher does, however that ends


class ServiceDied(RuntimeError):
    """A service ended while the run needed it; the message names it, its exit status and its log's last lines."""

    def __init__(self, name: str, returncode: int, tail: str):
        self.name, self.returncode, self.tail = name, returncode, tail
        super().__init__(f"{name} {describe_exit(returncode)}; last lines of its log:\n{tail}")


def describe_exit(returncode: int) -> str:
    if returncode < 0:
        with contextlib.suppress(ValueError):
            return f"was killed by {signal.Signals(-returncode).name}"
    return f"exited with status {returncode}"


@dataclass
class Service:
    """One started process: its log, and the liveliness token it declares once it is on the bus."""

    name: str
    proc: subprocess.Popen
    log_path: Path
    token: tuple[str, str] | None = None
    stop_last: bool = False
    """Stopped after the others (a router: the others leave the bus through it)."""


class Cluster:
    """See the module docstring."""

    def __init__(self, run: str, logs: Path, *, command: Sequence[str] | None = None, cwd: Path | None = None, grace_s: float = 10.0):
        self.run = keys.validate_name(run, "run")
        self.logs = Path(logs)
        self.logs.mkdir(parents=True, exist_ok=True)
        self.command = list(command or lfi_command())
        self.cwd, self.grace_s = cwd, grace_s
        self.services: dict[str, Service] = {}
        self.session: zenoh.Session | None = None
        self._bus = contextlib.ExitStack()
        self._events: queue.Queue[AliveEvent] = queue.Queue()
        self.alive: set[tuple[str, str]] = set()
        """(role, id) of every liveliness token of the run present now (after `join`)."""
        self._reported: set[str] = set()

    @property
    def procs(self) -> dict[str, subprocess.Popen]:
        return {name: s.proc for name, s in self.services.items()}

    # -- starting -------------------------------------------------------------------------
    def start(self, name: str, *args: str, token: tuple[str, str] | None = None, stop_last: bool = False) -> subprocess.Popen:
        """Start ``lfi <args>`` as service ``name``, its output appended to ``<logs>/<name>.log``.

        ``token``: the (role, id) of the liveliness token it declares, for `wait_on_bus`;
        ``stop_last``: `close` stops it once the others have ended (a router)."""
        if name in self.services and self.services[name].proc.poll() is None:
            raise ValueError(f"a service called {name} is already running")
        path = self.logs / f"{name}.log"
        with open(path, "ab") as out:  # the child holds its own copy of the descriptor
            proc = subprocess.Popen([*self.command, *args], stdout=out, stderr=subprocess.STDOUT, env=child_environment(), cwd=self.cwd)
        self.services[name] = Service(name, proc, path, token, stop_last)
        self._reported.discard(name)
        return proc

    def join(self, options: ZenohOptions, timeout: float = 30.0, router: str | None = None) -> zenoh.Session:
        """Open the launcher's session (retrying until the router answers) and follow the run's liveliness.

        ``router``: the name of the service that is that router, if it is ours: its
        death ends the wait at once."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.session = self._bus.enter_context(open_session(options))
                break
            except BusUnreachable:
                if router is not None:
                    self._raise_if_ended(router)
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        self._bus.enter_context(watch_alive(self.session, self.run, self._events))
        return self.session

    def present(self, settle_s: float = 1.0) -> set[tuple[str, str]]:
        """The run's liveliness tokens, waiting ``settle_s`` first for the watch's history (the tokens that were
        there before `join`) to come in. (A liveliness ``get`` would be quicker, but in Zenoh 1.10 it answers
        nothing on some sessions that also hold a liveliness subscriber.)"""
        self._need_session()
        time.sleep(settle_s)
        self._drain()
        return set(self.alive)

    def wait_on_bus(self, names: Iterable[str], timeout: float = 120.0) -> None:
        """Wait until every named service has declared its token; `ServiceDied` if one ends first, TimeoutError after ``timeout``."""
        waiting = {name: self.services[name].token for name in names}
        deadline = time.monotonic() + timeout
        while True:
            self._drain()
            waiting = {name: token for name, token in waiting.items() if token is not None and token not in self.alive}
            if not waiting:
                return
            for name in waiting:
                self._raise_if_ended(name)
            if time.monotonic() > deadline:
                raise TimeoutError(f"not on the bus after {timeout:.0f} s: {', '.join(sorted(waiting))} (see their logs in {self.logs})")
            time.sleep(0.05)

    # -- watching -------------------------------------------------------------------------
    def exited(self) -> list[tuple[str, int]]:
        """(name, exit status) of each service that ended since the last call; each is reported once."""
        self._drain()
        out = []
        for name, s in self.services.items():
            code = s.proc.poll()
            if code is not None and name not in self._reported:
                self._reported.add(name)
                out.append((name, code))
        return out

    def died(self, name: str) -> ServiceDied:
        """The error saying that ``name`` ended, with the tail of its log."""
        return ServiceDied(name, self.services[name].proc.returncode, self.tail(name))

    def log(self, name: str) -> str:
        """Everything ``name`` has written so far ("" before it starts)."""
        path = self.services[name].log_path if name in self.services else self.logs / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def tail(self, name: str, lines: int = 20) -> str:
        return "\n".join(self.log(name).splitlines()[-lines:])

    def wait(self, name: str, timeout: float | None = None) -> int:
        """The exit status of ``name`` once it ends (subprocess.TimeoutExpired after ``timeout``)."""
        return self.services[name].proc.wait(timeout)

    # -- stopping -------------------------------------------------------------------------
    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to ``name`` and wait for it to end."""
        proc = self.services[name].proc
        proc.send_signal(sig)
        proc.wait(30)

    def stop(self, names: Iterable[str] | None = None) -> None:
        """TERM the named services (default: all), then KILL those still running after the grace period."""
        procs = [self.services[n].proc for n in (self.services if names is None else names)]
        running = [p for p in procs if p.poll() is None]
        for p in running:
            with contextlib.suppress(ProcessLookupError):
                p.terminate()
        deadline = time.monotonic() + self.grace_s
        for p in running:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("pid %d did not stop within %.0f s of TERM; killing it", p.pid, self.grace_s)
                p.kill()
                p.wait(10)

    def close(self) -> None:
        """Leave the bus, then stop every process this cluster started (routers last)."""
        self._bus.close()
        self.session = None
        self.stop([n for n, s in self.services.items() if not s.stop_last])
        self.stop([n for n, s in self.services.items() if s.stop_last])

    def __enter__(self) -> Cluster:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals ------------------------------------------------------------------------
    def _need_session(self) -> zenoh.Session:
        if self.session is None:
            raise RuntimeError("join() the bus first")
        return self.session

    def _drain(self) -> None:
        while True:
            try:
                event = self._events.get_nowait()
            except queue.Empty:
                return
            (self.alive.add if event.alive else self.alive.discard)((event.role, event.ident))

    def _raise_if_ended(self, name: str) -> None:
        if self.services[name].proc.poll() is not None:
            self._reported.add(name)
            raise self.died(name)
