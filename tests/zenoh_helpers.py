"""Real Zenoh on loopback for tests: a router on a free port, client options for it, and polling with deadlines.

Imported as ``zenoh_helpers`` (tests/conftest.py puts tests/ on sys.path). A test
module starts one router (``with RouterThread() as router``, ~0.5 s to open) and opens
client sessions with ``open_session(router.client_options())``; multicast scouting
and gossip are off, so nothing outside the test's own sessions is seen.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

from common.bus import ZenohOptions
from common.credentials import Secrets
from services.router import DEFAULT_CONFIG, run_router


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the kernel picked it for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate: Callable[[], object], timeout: float = 5.0, interval: float = 0.005) -> bool:
    """Poll ``predicate`` until it is true (True) or ``timeout`` seconds pass (False)."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval)


class RouterThread:
    """`services.router.run_router` with the deployed config file, on a free loopback port, in a thread.

    Without ``secrets`` it has no security (unit tests of one service); with a run's
    secrets folder (`services.lab.launcher.credentials.make_secrets`) it is a secured router of that run."""

    def __init__(self, port: int | None = None, secrets: Path | None = None, listen: list[str] | None = None):
        self.secrets, self.listen = secrets, list(listen or [])
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="test-router", daemon=True)

    def _run(self) -> None:
        try:
            run_router([self.endpoint, *self.listen], DEFAULT_CONFIG, self._stop, ready=self._ready, secrets=self.secrets)
        except BaseException as e:  # reported by __enter__ instead of vanishing with the thread
            self._error = e
            self._ready.set()

    def client_options(self, user: str | None = None, **changes) -> ZenohOptions:
        """Options of a client of this router; ``user``: log in as that user of its secrets."""
        if user is not None:
            assert self.secrets is not None, "an insecure router has no users"
            changes["credentials"] = str(Secrets(self.secrets).credentials_file(user))
        return ZenohOptions(**{"mode": "client", "connect": [self.endpoint], "gossip": False, **changes})

    def __enter__(self) -> RouterThread:
        self._thread.start()
        if not self._ready.wait(10) or self._error is not None:
            self._stop.set()
            raise RuntimeError(f"test router on {self.endpoint} did not start") from self._error
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(10)
