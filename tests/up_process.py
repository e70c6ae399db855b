"""`deploy/up.sh` run as a child in its own process group, its output kept line by line as it comes.

Used by tests/test_supervise.py and tools/chaos.py, which kill its services and follow
the launcher's lines (start, restart, done)::

    up = UpProcess(runs_dir, "sup", free_port(), "--actors", "2")
    os.kill(up.pid("router"), signal.SIGKILL)
    up.wait_for(r"^up: router was killed by SIGKILL; restarted it", 30)
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


class UpProcess:
    def __init__(self, runs_dir: Path, run: str, port: int, *args: str, echo: bool = False):
        env = {k: v for k, v in os.environ.items() if k != "SDL_VIDEODRIVER"}
        cmd = ["bash", str(ROOT / "deploy" / "up.sh"), "--runs-dir", str(runs_dir), "--port", str(port), "--run", run, *args]
        self.port, self.echo = port, echo
        self.started = time.monotonic()
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))
            if self.echo:
                print(f"  | {line.rstrip()}", flush=True)

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        """The first line matching ``pattern``; AssertionError if the launcher ends or ``timeout`` passes first."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if m := re.search(pattern, line):
                    return m
            assert self.p.poll() is None, "\n".join(self.lines[-40:])
            time.sleep(0.05)
        raise AssertionError(f"no line like {pattern!r} within {timeout} s:\n" + "\n".join(self.lines[-40:]))

    def count(self, pattern: str) -> int:
        return sum(1 for line in list(self.lines) if re.search(pattern, line))

    def wait_for_count(self, pattern: str, n: int, timeout: float) -> bool:
        """Whether ``n`` lines match ``pattern`` before the launcher ends or ``timeout`` passes."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and self.p.poll() is None:
            if self.count(pattern) >= n:
                return True
            time.sleep(0.02)
        return self.count(pattern) >= n

    def pid(self, name: str) -> int:
        """The pid of ``name`` now: from its start line, or its last restart line."""
        found = []
        for line in list(self.lines):
            m = re.match(rf"up: {name} \(pid (\d+)\)", line) or re.match(rf"up: {name} .*; restarted it.*\(pid (\d+);", line)
            if m:
                found.append(int(m.group(1)))
        if not found:
            raise LookupError(f"no pid of {name} in the launcher's output")
        return found[-1]

    def close(self) -> None:
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGKILL)
        self._reader.join(5)
