"""A real cluster for tests: a router on a free loopback port and `lfi` services as processes.

Imported as ``cluster_helpers`` (tests/conftest.py puts tests/ on sys.path)::

    with Cluster(tmp_path, "r1") as c:
        c.start("learner", "learner", "--iterations", "2", ...)
        c.start("actor-0", "actor", "--id", "car-0", ...)
        assert c.wait("learner", timeout=120) == 0

Each service logs to ``<tmp>/logs/<name>.log``; every process is stopped on exit.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from zenoh_helpers import RouterThread

LFI = [sys.executable, "-m", "services.cli"]


class Cluster:
    def __init__(self, tmp_path: Path, run: str):
        self.tmp, self.run = Path(tmp_path), run
        self.runs_dir = self.tmp / "runs"
        self.logs = self.tmp / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.router = RouterThread()
        self.procs: dict[str, subprocess.Popen] = {}

    @property
    def endpoint(self) -> str:
        return self.router.endpoint

    def __enter__(self) -> Cluster:
        self.router.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        for name in list(self.procs):
            self.stop(name)
        self.router.__exit__(*exc)

    def common(self, command: str) -> list[str]:
        args = ["--run", self.run, "--connect", self.endpoint]
        if command in ("learner", "actor"):
            args += ["--runs-dir", str(self.runs_dir)]
        return args

    def start(self, name: str, command: str, *args: str) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.pop("SDL_VIDEODRIVER", None)
        log = open(self.logs / f"{name}.log", "a")
        proc = subprocess.Popen([*LFI, command, *self.common(command), *args], stdout=log, stderr=subprocess.STDOUT, env=env, cwd=Path(__file__).parent.parent)
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text() if path.exists() else ""

    def wait_for_log(self, name: str, pattern: str, timeout: float = 60.0) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(pattern, self.log(name))
            if m:
                return m
            proc = self.procs.get(name)
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f"{name} exited with {proc.returncode} before logging {pattern!r}:\n{self.log(name)[-3000:]}")
            time.sleep(0.05)
        raise AssertionError(f"{name} did not log {pattern!r} within {timeout} s:\n{self.log(name)[-3000:]}")

    def wait(self, name: str, timeout: float = 120.0) -> int:
        try:
            return self.procs[name].wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{name} still running after {timeout} s:\n{self.log(name)[-3000:]}") from None

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        proc = self.procs[name]
        proc.send_signal(sig)
        proc.wait(30)

    def stop(self, name: str) -> None:
        proc = self.procs.pop(name)
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
