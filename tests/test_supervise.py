"""Supervision: `lfi up` restarts what crashes, a few times, and says so; a crash loop ends the run.

- `Supervisor` with real child processes (a one-line Python program as the "service"):
  a crash is restarted with the same arguments (the learner with ``--resume``), a line
  each; bad settings (exit 2) or giving up (exit 3) are not restarted; more restarts
  than allowed within the window is a `CrashLoop`; the window slides.
- `deploy/up.sh` end to end: kill -9 of the router, the overseer, the monitor, the
  learner and an actor during one bounded run; each is restarted with a line on the
  terminal and the run completes, every segment stored exactly once.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sys
import time
from pathlib import Path

import pytest

from common.process import EXIT_GAVE_UP
from factories import log_records
from services.lab.launcher.cluster import Cluster, ServiceDied
from services.lab.launcher.supervise import CrashLoop, Supervisor, is_crash
from services.lab.launcher.up import Planned
from services.learner.dataset import SegmentStore
from test_up import ours
from up_process import UpProcess
from zenoh_helpers import free_port


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def exits_with(code: int) -> list[str]:
    """A "service" that prints its arguments and exits with ``code`` at once."""
    return [sys.executable, "-c", f"import sys; print('args', sys.argv[1:]); sys.exit({code})"]


def ended(c: Cluster, name: str) -> int:
    code = c.wait(name, 30)
    assert (name, code) in c.exited()
    return code


def test_a_crash_is_restarted_with_its_arguments_and_a_crash_loop_ends_the_run(tmp_path):
    said: list[str] = []
    clock = Clock()
    planned = {name: Planned(name, (name, "--run", "r1"), (name, "main")) for name in ("learner", "overseer")}
    with Cluster("r1", tmp_path / "logs", command=exits_with(1)) as c:
        sup = Supervisor(c, planned, restarts=2, window_s=60.0, say=said.append, clock=clock)
        c.start("learner", *planned["learner"].args)
        sup.restart("learner", ended(c, "learner"))
        assert re.fullmatch(
            r"learner exited with status 1; restarted it with --resume \(pid \d+; restart 1 of 2 allowed within 60 s\) -> .*learner\.log", said[-1]
        )
        ended(c, "learner")
        assert c.log("learner").splitlines() == ["args ['learner', '--run', 'r1']", "args ['learner', '--run', 'r1', '--resume']"]
        c.start("overseer", *planned["overseer"].args)
        for n in (1, 2):
            clock.now += 10.0
            sup.restart("overseer", ended(c, "overseer"))
            assert f"restart {n} of 2" in said[-1] and "--resume" not in said[-1]
        clock.now += 10.0
        with pytest.raises(CrashLoop, match=r"overseer exited with status 1 again, after 2 restarts within 60 s: a crash loop"):
            sup.restart("overseer", ended(c, "overseer"))
        # The window slides: 60 s after the first of them, one more restart is allowed.
        clock.now += 41.0
        sup.restart("overseer", 1)
        assert "restart 2 of 2" in said[-1] and sup.count["overseer"] == 3
    assert [is_crash(code) for code in (-9, -15, 1, 0, 2, EXIT_GAVE_UP)] == [True, True, True, False, False, False]


def test_what_is_no_crash_is_not_restarted_and_the_monitor_keeps_its_recording(tmp_path):
    said: list[str] = []
    run_dir = tmp_path / "r1"
    run_dir.mkdir()
    planned = {name: Planned(name, (name,), (name, "main")) for name in ("learner", "monitor")}
    for code in (2, EXIT_GAVE_UP):
        with Cluster("r1", tmp_path / f"logs-{code}", command=exits_with(code)) as c:
            sup = Supervisor(c, planned, restarts=3, window_s=60.0, say=said.append, run_dir=run_dir)
            c.start("learner", "learner")
            with pytest.raises(ServiceDied, match=f"learner exited with status {code}"):
                sup.restart("learner", ended(c, "learner"))
            assert not sup.count
    assert said == ["learner gave up (exit status 3); not restarting it"]
    with Cluster("r1", tmp_path / "logs", command=exits_with(1)) as c:
        sup = Supervisor(c, planned, restarts=0, window_s=60.0, say=said.append, run_dir=run_dir)
        c.start("monitor", "monitor")
        with pytest.raises(ServiceDied):  # --restarts 0: a crash ends the run, as before supervision
            sup.restart("monitor", ended(c, "monitor"))
        sup = Supervisor(c, planned, restarts=3, window_s=60.0, say=said.append, run_dir=run_dir)
        for n in (1, 2):
            (run_dir / "monitor.rrd").write_bytes(b"recording %d" % n)
            sup.restart("monitor", 1)
            assert f"its recording so far is {run_dir / f'monitor-{n}.rrd'}" in said[-1]
            ended(c, "monitor")
    assert [(run_dir / f"monitor-{n}.rrd").read_bytes() for n in (1, 2)] == [b"recording 1", b"recording 2"]
    # A monitor that had started a live viewer: the new one feeds it, not a second one on the same port.
    viewer = {"monitor": Planned("monitor", ("monitor", "--viewer", "serve", "--runs-dir", "runs"), ("monitor", "main"))}
    with Cluster("r1", tmp_path / "logs-viewer", command=exits_with(1)) as c:
        sup = Supervisor(c, viewer, restarts=3, window_s=60.0, say=said.append)
        c.start("monitor", "monitor")
        sup.restart("monitor", ended(c, "monitor"))
        ended(c, "monitor")
        args = c.log("monitor").splitlines()[-1]
    assert args == "args ['monitor', '--viewer', 'connect', '--viewer-url', 'rerun+http://127.0.0.1:9876/proxy', '--runs-dir', 'runs']"
    assert "feeding the live viewer still at rerun+http://127.0.0.1:9876/proxy" in said[-1]


def test_up_restarts_each_service_killed_during_a_run_and_the_run_completes(tmp_path):
    up = UpProcess(tmp_path, "sup", free_port(), "--actors", "2", "--scenario", "racetrack", "--iterations", "5", "--minutes-per-iteration", "1.0",
            "--bc-minutes", "0.3", "--bc-steps", "4", "--train-steps", "3", "--restarts", "2", "--bank-episodes", "0")  # fmt: skip
    run = tmp_path / "sup"
    outages: dict[str, float] = {}
    try:
        log = run / "logs" / "actor-0.log"
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and "iteration 1: drive for" not in (log.read_text() if log.exists() else ""):
            time.sleep(0.1)
        for name in ("router", "overseer", "monitor", "learner", "actor-1"):
            killed = time.monotonic()
            os.kill(up.pid(name), signal.SIGKILL)
            up.wait_for(rf"^up: {name} was killed by SIGKILL; restarted it", 30)
            outages[name] = time.monotonic() - killed
            if name == "router":  # with the arguments it was first started with: the run's secrets, enforced again
                argv = (Path("/proc") / str(up.pid("router")) / "cmdline").read_bytes().split(b"\0")
                assert argv[argv.index(b"--secrets") + 1] == str(run / "secrets").encode() and b"--insecure" not in argv
            time.sleep(1.0)
        up.p.wait(timeout=300)
    finally:
        up.close()
    out = "\n".join(up.lines)
    assert up.p.returncode == 0, out[-4000:]
    assert len(re.findall(r"^up: \S+ was killed by SIGKILL; restarted it", out, re.M)) == 5
    assert "restarted it with --resume" in out and "iter | version" in out
    assert [json.loads(x)["iteration"] for x in (run / "metrics.jsonl").read_text().splitlines()] == [0, 1, 2, 3, 4]
    with SegmentStore(run / "dataset") as store:
        ids = [seg.segment_id for seg in store.segments()]
    assert len(ids) == len(set(ids)) == log_records(run / "dataset") > 0
    assert not any((run / "spool").rglob("*.seg"))
    assert (run / "monitor.rrd").exists() and (run / "monitor-1.rrd").exists()
    assert ours(up.port) == []
    print("restart noticed after kill -9 (s): " + ", ".join(f"{n} {t:.2f}" for n, t in outages.items()))
