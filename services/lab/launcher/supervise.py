"""Supervision for `lfi up`: a service that crashes is started again, a few times, each with a line on the terminal.

`Supervisor` decides and restarts; `services/lab/launcher/up.py` hands it each service that ended
before the run did. A crash (killed by a signal, or exit status 1: an uncaught error) is
restarted with the arguments it was first started with, and the rest of the run carries
it through: the Zenoh clients reconnect to a restarted router by themselves, a restarted
overseer answers states sent again, the learner is started with ``--resume`` (its
checkpoint, its data set and its metrics file on disk), an actor takes up its spool
(what it had cut but not had acknowledged is sent again, and stored once), and a
restarted monitor writes a new recording beside the old one (``monitor-<n>.rrd``, then
``monitor.rrd`` again: open them together with ``rerun runs/<run>/*.rrd``) and feeds the
live viewer the dead one had started, if any (it outlives its monitor). Another exit
status is no crash (2: bad settings; 3, `common.process.EXIT_GAVE_UP`: the learner gave
up waiting for reports) and ends the run, as does a crash loop: more than ``restarts``
restarts of one service within ``window_s``::

    supervisor = Supervisor(cluster, {p.name: p for p in plan(settings)}, restarts=3, window_s=300, say=say)
    for name, code in cluster.exited():
        supervisor.restart(name, code)       # restarts it, or raises ServiceDied / CrashLoop
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Protocol

from common.process import EXIT_GAVE_UP
from services.lab.launcher.cluster import Cluster, ServiceDied, describe_exit
from services.monitor.settings import DEFAULT_GRPC_PORT

CRASHED = 1
"""The exit status of an uncaught error: a crash, restarted."""
RECORDING = "monitor.rrd"
"""The monitor's recording in the run's folder (services/monitor/viewer.py writes it there)."""


class Startable(Protocol):
    """What the supervisor needs of a planned service (`services.lab.launcher.up.Planned`)."""

    @property
    def name(self) -> str: ...

    @property
    def args(self) -> tuple[str, ...]: ...

    @property
    def token(self) -> tuple[str, str] | None: ...


class CrashLoop(ServiceDied):
    """A service died more than its restarts allow within the window: the run ends."""

    def __init__(self, name: str, returncode: int, tail: str, restarts: int, window_s: float):
        super().__init__(name, returncode, tail)
        self.restarts, self.window_s = restarts, window_s

    def __str__(self) -> str:
        return (
            f"{self.name} {describe_exit(self.returncode)} again, after {self.restarts} restarts within {self.window_s:.0f} s: "
            f"a crash loop, so the run ends; last lines of its log:\n{self.tail}"
        )


def is_crash(returncode: int) -> bool:
    """Killed by a signal, or an uncaught error: worth starting again. Not a clean exit, bad settings or giving up."""
    return returncode < 0 or returncode == CRASHED


class Supervisor:
    """See the module docstring. ``planned``: every service it may restart, by name; ``run_dir``: where the monitor's recording is."""

    def __init__(
        self,
        cluster: Cluster,
        planned: Mapping[str, Startable],
        *,
        restarts: int,
        window_s: float,
        say: Callable[[str], None],
        run_dir: Path | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        if restarts < 0 or not window_s > 0:
            raise ValueError(f"restarts must be >= 0 and window_s > 0, got {restarts} and {window_s}")
        self.cluster, self.planned, self.restarts, self.window_s = cluster, dict(planned), restarts, window_s
        self.say, self.run_dir, self.clock = say, run_dir, clock
        self.history: dict[str, collections.deque[float]] = collections.defaultdict(collections.deque)
        """When each service was restarted, within the window."""
        self.count: collections.Counter[str] = collections.Counter()
        """Restarts of each service over the whole run."""

    def restart(self, name: str, returncode: int) -> None:
        """Start ``name`` again after it ended with ``returncode``; ServiceDied if that is no crash, CrashLoop past the limit."""
        if name not in self.planned or not is_crash(returncode) or self.restarts == 0:
            if returncode == EXIT_GAVE_UP:
                self.say(f"{name} gave up (exit status {EXIT_GAVE_UP}); not restarting it")
            raise self.cluster.died(name)
        now = self.clock()
        recent = self.history[name]
        while recent and now - recent[0] > self.window_s:
            recent.popleft()
        if len(recent) >= self.restarts:
            raise CrashLoop(name, returncode, self.cluster.tail(name), self.restarts, self.window_s)
        recent.append(now)
        self.count[name] += 1
        planned = self.planned[name]
        args = list(planned.args)
        how = ""
        if name == "learner" and "--resume" not in args:
            args.append("--resume")
            how = " with --resume"
        if name == "monitor":
            how = self._set_recording_aside()
            args, fed = _feed_the_live_viewer(args)
            how += fed
        proc = self.cluster.start(name, *args, token=planned.token, stop_last=planned.token is None)
        self.say(
            f"{name} {describe_exit(returncode)}; restarted it{how} (pid {proc.pid}; restart {len(recent)} of {self.restarts} "
            f"allowed within {self.window_s:.0f} s) -> {self.cluster.logs / (name + '.log')}"
        )

    def _set_recording_aside(self) -> str:
        """The dead monitor's recording gets a name of its own: the new monitor starts ``monitor.rrd`` afresh."""
        if self.run_dir is None or not (self.run_dir / RECORDING).exists():
            return ""
        n = 1
        while (self.run_dir / f"monitor-{n}.rrd").exists():
            n += 1
        aside = self.run_dir / f"monitor-{n}.rrd"
        (self.run_dir / RECORDING).rename(aside)
        return f" (its recording so far is {aside})"


def _feed_the_live_viewer(args: list[str]) -> tuple[list[str], str]:
    """A monitor that had started a live viewer (``--viewer spawn|serve``) left it running when it died: the new
    monitor connects to that one (``--viewer connect``) rather than fail to start a second on the same port."""
    if "--viewer" not in args:
        return args, ""
    i = args.index("--viewer")
    if args[i + 1] not in ("spawn", "serve"):
        return args, ""
    url = f"rerun+http://127.0.0.1:{DEFAULT_GRPC_PORT}/proxy"
    return [*args[:i], "--viewer", "connect", "--viewer-url", url, *args[i + 2 :]], f" (feeding the live viewer still at {url})"
