"""Training beside other work: torch's threads wait passively, and the bench's load part measures it."""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.threads import prefer_passive_waiting
from services.learner.throughput import busy_processes, ratio_spread

CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def test_the_wait_policy_is_passive_unless_the_user_set_one():
    env = {"PATH": "/usr/bin"}
    assert prefer_passive_waiting(env) == "PASSIVE" and env["OMP_WAIT_POLICY"] == "PASSIVE"
    assert prefer_passive_waiting({"OMP_WAIT_POLICY": "ACTIVE"}) == "ACTIVE"


@pytest.mark.parametrize("entry", ["services.cli", "services.lab.experiments.ladder"])
def test_every_entry_point_sets_it_before_torch_is_loaded(entry):
    code = f"import os\nimport {entry}\nprint(os.environ.get('OMP_WAIT_POLICY'))"
    probe = (
        "import builtins, os\nreal = builtins.__import__\n"
        "def guard(name, *a, **k):\n"
        "    if name == 'torch' and 'OMP_WAIT_POLICY' not in os.environ:\n"
        "        raise SystemExit('torch imported before the wait policy was set')\n"
        "    return real(name, *a, **k)\n"
        "builtins.__import__ = guard\n"
    ) + code
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split()[-1] == "PASSIVE"
    kept = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env | {"OMP_WAIT_POLICY": "ACTIVE"}, timeout=120)
    assert kept.stdout.split()[-1] == "ACTIVE"


def test_ratios_are_per_round_and_their_spread_is_reported():
    row = ratio_spread(idle=[1000.0, 900.0, 1100.0], loaded=[600.0, 450.0, 770.0])
    assert row["idle"] == 1000.0 and row["loaded"] == 600.0
    assert row["ratio"] == pytest.approx(0.6) and row["ratio_min"] == pytest.approx(0.5) and row["ratio_max"] == pytest.approx(0.7)
    with pytest.raises(ValueError):
        ratio_spread(idle=[1.0, 2.0], loaded=[1.0])


def test_busy_processes_burn_cpu_only_while_running_and_are_gone_after():
    with busy_processes(2) as running:
        pids = [int(p) for p in os.listdir("/proc") if p.isdigit() and _is_busy_child(int(p))]
        assert len(pids) == 2
        before = [cpu_seconds(p) for p in pids]
        time.sleep(0.6)
        paused = [cpu_seconds(p) - b for p, b in zip(pids, before)]
        running(True)
        time.sleep(0.6)
        running(False)
        ran = [cpu_seconds(p) - b - d for p, b, d in zip(pids, before, paused)]
    assert max(paused) <= 0.02, paused
    assert min(ran) >= 0.05, ran  # a busy loop on a shared 2-core machine gets well over a tenth of its 0.6 s
    time.sleep(0.1)
    assert not any(os.path.exists(f"/proc/{p}") and _state(p) != "Z" for p in pids)


def _is_busy_child(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        cmdline = Path(f"/proc/{pid}/cmdline").read_text()
    except OSError:
        return False
    ppid = int(stat.rsplit(")", 1)[1].split()[1])
    return ppid == os.getpid() and "while True" in cmdline


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "gone"
