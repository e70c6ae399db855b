"""Process plumbing shared by the service commands: a stop event that SIGINT and SIGTERM set, the
exit status of a service that gave up (which a supervisor does not restart), a service that
ends with its launcher however the launcher ends (`die_with_launcher`), and who holds a
TCP port (`describe_port_holder`)."""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

log = logging.getLogger(__name__)

EXIT_GAVE_UP = 3
"""A service that gave up waiting for the others (the learner's barrier, with no report phase after phase):
restarting it would not help, so `lfi up` ends the run instead."""


def stop_on_signals() -> threading.Event:
    """An event set by the first SIGINT or SIGTERM; a second one exits at once."""
    stop = threading.Event()

    def handler(signum, _frame):
        if stop.is_set():
            raise SystemExit(128 + signum)
        log.info("%s: stopping", signal.Signals(signum).name)
        if launcher_gone():
            deadline_exit()
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


LAUNCHER_ENV = "LFI_LAUNCHER_PID"
"""Set by a launcher (`services/lab/launcher/cluster.py`) in each service's environment: the pid the service must not outlive."""

LAUNCHER_GONE_GRACE_S = 1.0
"""After its launcher dies, how long a service has to stop by itself (SIGTERM) before it exits anyway."""

PR_SET_PDEATHSIG = 1
"""prctl(2): the signal this process gets when the thread that started it ends (Linux)."""


def launcher_environment(env: dict[str, str]) -> dict[str, str]:
    """`env` for a service of this process: it ends when this process does (`die_with_launcher`)."""
    return {**env, LAUNCHER_ENV: str(os.getpid())}


def die_with_launcher(poll_s: float = 0.2) -> None:
    """If a launcher started this process, end with it, however it ends (a kill -9 too).

    On Linux the kernel sends SIGTERM when the launcher dies (prctl PR_SET_PDEATHSIG); on
    any system a daemon thread notices the parent gone within `poll_s`. Either way the
    service gets SIGTERM, stops as it does on Ctrl-C, and exits after
    `LAUNCHER_GONE_GRACE_S` if it has not. The variable is removed here, so that what
    this service starts does not mistake its launcher for theirs."""
    global _launcher
    value = os.environ.pop(LAUNCHER_ENV, None)
    if value is None:
        return
    launcher = _launcher = int(value)
    told = False  # by the kernel, the moment the launcher dies
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            told = ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) == 0
    threading.Thread(target=_watch_launcher, args=(launcher, poll_s, told), name="launcher-watch", daemon=True).start()


_launcher: int | None = None
"""The pid of the launcher this process ends with (`die_with_launcher`); None: none."""


def launcher_gone() -> bool:
    """Whether this process had a launcher and it is gone (this process has another parent now)."""
    return _launcher is not None and os.getppid() != _launcher


def deadline_exit() -> None:
    """End this process `LAUNCHER_GONE_GRACE_S` from now whatever it is doing: SIGALRM, which
    nothing here handles, ends it in the kernel, even while a call holds the GIL."""
    if signal.getitimer(signal.ITIMER_REAL)[0] == 0:
        signal.setitimer(signal.ITIMER_REAL, LAUNCHER_GONE_GRACE_S)


def _watch_launcher(launcher: int, poll_s: float, told: bool) -> None:
    while os.getppid() == launcher:
        time.sleep(poll_s)
    log.warning("the launcher (pid %d) is gone: stopping", launcher)
    deadline_exit()
    if not told:  # a second SIGTERM would cut the graceful stop short
        os.kill(os.getpid(), signal.SIGTERM)


def port_holder(port: int) -> tuple[int, str] | None:
    """The pid and command line of the process listening on TCP `port` on any local address, if
    this user may see it (Linux `/proc`); None if no listener is found."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError):
            for row in Path(table).read_text().splitlines()[1:]:
                fields = row.split()
                if fields[3] == "0A" and int(fields[1].rsplit(":", 1)[1], 16) == port:  # 0A: LISTEN
                    inodes.add(f"socket:[{fields[9]}]")
    for proc in Path("/proc").glob("[0-9]*"):
        with contextlib.suppress(OSError):
            if any(os.readlink(fd) in inodes for fd in (proc / "fd").iterdir()):
                return int(proc.name), (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    return None


def describe_port_holder(port: int) -> str:
    """Who holds `port`, in words: its pid and command, and for an lfi router of a secured run, the run."""
    holder = port_holder(port)
    if holder is None:
        return f"port {port} is taken (by a process this user cannot see)"
    pid, cmdline = holder
    said = f"port {port} is taken by pid {pid}: {cmdline}"
    words = cmdline.split()
    if "router" in words and any(w.endswith(("/lfi", "services.cli")) for w in words):
        run = _router_run(words)
        said += f" (the lfi router of run {run!r}" if run else " (an lfi router"
        said += f"; stop it with kill {pid}, or pick another --port)"
    return said


def _router_run(words: list[str]) -> str | None:
    """The run of an lfi router's command line: the one its --secrets folder was made for."""
    if "--secrets" not in words or words.index("--secrets") + 1 >= len(words):
        return None
    acl = Path(words[words.index("--secrets") + 1]) / "acl.json"
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        return str(json.loads(acl.read_text())["run"])
    return None
