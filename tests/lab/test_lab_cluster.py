"""The launcher's `Cluster` with real processes: deaths reported with their log, TERM then KILL for its own PIDs only,
services awaited by their liveliness tokens on a real router; and `lfi up` stopping the run when a service dies."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.lab.launcher.cluster import Cluster, ServiceDied
from zenoh_helpers import RouterThread, free_port

PYTHON = [sys.executable, "-c"]
ROOT = Path(__file__).parents[2]
SLEEP = "import time; print('up', flush=True); time.sleep(600)"
STUBBORN = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True); time.sleep(600)"


def token_after(endpoint: str, delay: float, ident: str = "t-0") -> str:
    """A child that joins the router and declares lfi/lab/alive/actor/<ident> after ``delay`` s."""
    return (
        "import time\nfrom common.bus import ZenohOptions, open_session, declare_alive\n"
        f"with open_session(ZenohOptions(connect=[{endpoint!r}], gossip=False)) as s:\n"
        f"    time.sleep({delay}); t = declare_alive(s, 'lab', 'actor', {ident!r}); time.sleep(600)\n"
    )


def wait_for_output(c: Cluster, name: str, text: str = "up", timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while text not in c.log(name):
        assert time.monotonic() < deadline, c.log(name)
        time.sleep(0.02)


def test_a_service_that_dies_is_reported_once_with_its_status_and_the_tail_of_its_log(tmp_path):
    with Cluster("lab", tmp_path / "logs", command=PYTHON) as c:
        c.start("bad", "import sys\nfor i in range(30): print('line', i)\nprint('the reason'); sys.exit(3)")
        c.start("good", SLEEP)
        assert c.wait("bad", 20) == 3
        assert c.exited() == [("bad", 3)] and c.exited() == []
        error = c.died("bad")
        lines = str(error).splitlines()
        assert lines[0] == "bad exited with status 3; last lines of its log:"
        assert lines[1:] == [f"line {i}" for i in range(11, 30)] + ["the reason"]  # the last 20
        assert (tmp_path / "logs" / "bad.log").read_text().count("\n") == 31
        c.kill("good", signal.SIGKILL)
        assert "was killed by SIGKILL" in str(c.died("good"))


def test_close_terms_then_kills_after_the_grace_period_and_leaves_other_processes_alone(tmp_path):
    stranger = subprocess.Popen([*PYTHON, SLEEP], stdout=subprocess.DEVNULL)
    try:
        c = Cluster("lab", tmp_path / "logs", command=PYTHON, grace_s=1.0)
        polite, stubborn = c.start("polite", SLEEP), c.start("stubborn", STUBBORN)
        router = c.start("router", SLEEP, stop_last=True)
        for name in ("polite", "stubborn", "router"):
            wait_for_output(c, name)
        start = time.monotonic()
        c.close()
        took = time.monotonic() - start
        assert (polite.returncode, stubborn.returncode, router.returncode) == (-signal.SIGTERM, -signal.SIGKILL, -signal.SIGTERM)
        assert 1.0 <= took < 5.0
        assert stranger.poll() is None  # not ours: untouched
    finally:
        stranger.kill()
        stranger.wait()


def test_wait_on_bus_returns_once_the_tokens_are_declared_and_names_a_service_that_died_first(tmp_path):
    with RouterThread() as router, Cluster("lab", tmp_path / "logs", command=PYTHON, cwd=ROOT) as c:
        c.join(router.client_options())
        c.start("slow", token_after(router.endpoint, 1.0, "t-0"), token=("actor", "t-0"))
        c.start("quick", token_after(router.endpoint, 0.0, "t-1"), token=("actor", "t-1"))
        start = time.monotonic()
        c.wait_on_bus(["slow", "quick"], timeout=60)
        assert time.monotonic() - start >= 1.0 and {("actor", "t-0"), ("actor", "t-1")} <= c.alive
        assert {("actor", "t-0"), ("actor", "t-1")} <= c.present()
        c.start("dies", "import sys; print('no router for me'); sys.exit(4)", token=("actor", "t-2"))
        with pytest.raises(ServiceDied, match=r"dies exited with status 4; last lines of its log:\nno router for me"):
            c.wait_on_bus(["dies"], timeout=60)
        c.start("never", SLEEP, token=("actor", "t-3"))
        with pytest.raises(TimeoutError, match="not on the bus after 1 s: never"):
            c.wait_on_bus(["never"], timeout=1.0)
        c.kill("slow", signal.SIGKILL)
        deadline = time.monotonic() + 20
        while ("actor", "t-0") in c.alive and time.monotonic() < deadline:
            c.exited()  # drains the liveliness events
            time.sleep(0.05)
        assert ("actor", "t-0") not in c.alive and ("actor", "t-1") in c.alive


def ours(port: int) -> list[str]:
    out = subprocess.run(["ps", "-eww", "-o", "pid,args"], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if f"127.0.0.1:{port}" in line]


def test_lfi_up_stops_the_run_with_the_dead_services_name_and_log_when_one_dies(tmp_path):
    """The monitor cannot open a window without a display: up names it, shows its log and stops everything."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER")}
    port = free_port()
    args = ["--runs-dir", str(tmp_path), "--port", str(port), "--run", "dies", "--viewer", "spawn", "--actors", "1"]
    p = subprocess.run([sys.executable, "-m", "services.cli", "up", *args], capture_output=True, text=True, env=env, cwd=ROOT, timeout=240)
    assert p.returncode == 2, p.stderr[-3000:]  # the monitor's own status
    assert "up: monitor exited with status 2; last lines of its log:" in p.stderr
    assert "--viewer spawn opens a window, but there is no display" in p.stderr
    assert "iter | version" not in p.stdout and "\x1b" not in p.stdout + p.stderr
    assert ours(port) == []
