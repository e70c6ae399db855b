"""A real cluster for tests: the launcher's `Cluster` with a router thread on a free loopback port.

Imported as ``cluster_helpers`` (tests/conftest.py puts tests/ on sys.path)::

    with Cluster(tmp_path, "r1") as c:
        c.start("learner", "learner", "--iterations", "2", ...)
        c.start("actor-0", "actor", "--id", "car-0", ...)
        assert c.wait("learner", timeout=120) == 0

Each service gets the run, the router and (learner, actor) ``<tmp>/runs`` as its
runs dir, and logs to ``<tmp>/logs/<name>.log``; every process is stopped on exit.
The bus is secured as `lfi up`'s is: the run's secrets in ``<tmp>/secrets`` (a user
for each role and for each of ``actors``), a router that enforces them, and each
service logged in as its own user (an actor as its ``--id``); a test's own session
logs in with ``c.router.client_options("<user>")``. ``secure=False``: an insecure
router, for what a secured one cannot be (one router for two runs).
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

from services.lab.launcher import cluster
from services.lab.launcher.credentials import make_secrets
from zenoh_helpers import RouterThread

LFI = [sys.executable, "-m", "services.cli"]
ROOT = Path(__file__).parent.parent


ACTORS = ("car-0", "car-1", "car-9", "truck-0", "truck-rt")
"""The actor users a test cluster's secrets hold (a router reads its users when it starts)."""
ROLE_OF = {"learner": "learner", "overseer": "overseer", "monitor": "monitor", "estop": "estop"}


class Cluster(cluster.Cluster):
    """``router_process``: the router is an ``lfi router`` child process (service "router", with the same
    secrets) that a test can kill and start again (`start_router`) on the same port, instead of a thread of the test."""

    def __init__(self, tmp_path: Path, run: str, *, secure: bool = True, actors: tuple[str, ...] = ACTORS, router_process: bool = False):
        self.tmp = Path(tmp_path)
        self.runs_dir = self.tmp / "runs"
        super().__init__(run, self.tmp / "logs", command=LFI, cwd=ROOT, grace_s=15.0)
        self.secrets = make_secrets(run, self.tmp / "secrets", actors) if secure else None
        self.router = RouterThread(secrets=self.secrets.root if self.secrets else None)
        self.router_process = router_process

    @property
    def endpoint(self) -> str:
        return self.router.endpoint

    def start_router(self) -> None:
        """Start the ``lfi router`` process on the cluster's port; returns once it listens."""
        security = ("--secrets", str(self.secrets.root)) if self.secrets is not None else ("--insecure",)
        super().start("router", "router", "--listen", self.endpoint, *security, stop_last=True)
        self.wait_for_log("router", r"listening on", 60, since=self.log("router").count("listening on"))

    def __enter__(self) -> Cluster:
        if self.router_process:
            self.start_router()
        else:
            self.router.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.close()
        finally:
            if not self.router_process:
                self.router.__exit__(*exc)

    def common(self, command: str, args: tuple[str, ...] = ()) -> list[str]:
        out = ["--run", self.run, "--connect", self.endpoint]
        if command in ("learner", "actor"):
            out += ["--runs-dir", str(self.runs_dir)]
        user = args[args.index("--id") + 1] if command == "actor" else ROLE_OF.get(command)
        if self.secrets is not None and user is not None:
            out += ["--credentials", str(self.secrets.credentials_file(user))]
        return out

    def start(self, name: str, command: str, *args: str, **options) -> subprocess.Popen:  # type: ignore[override]
        return super().start(name, command, *self.common(command, args), *args, **options)

    def wait_for_log(self, name: str, pattern: str, timeout: float = 60.0, since: int = 0) -> re.Match:
        """The first match of ``pattern`` in ``name``'s log, after its first ``since`` matches (those already there)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = list(re.finditer(pattern, self.log(name)))
            if len(found) > since:
                return found[since]
            proc = self.procs.get(name)
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f"{name} exited with {proc.returncode} before logging {pattern!r}:\n{self.log(name)[-3000:]}")
            time.sleep(0.05)
        raise AssertionError(f"{name} did not log {pattern!r} within {timeout} s:\n{self.log(name)[-3000:]}")

    def wait(self, name: str, timeout: float | None = 120.0) -> int:
        try:
            return super().wait(name, timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{name} still running after {timeout} s:\n{self.log(name)[-3000:]}") from None
