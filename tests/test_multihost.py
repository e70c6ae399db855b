"""The multi-host recipe of docs/running.md on loopback, secured as by default: host A makes the run's secrets and a
bundle for host B's actors (their credentials and the run's weights public key), and runs its router (TLS
towards "the LAN", here a second loopback port), learner and overseer, each as its own user; host B's
router meshes with A's over TLS with the bundle, and its actors start by `lfi up --connect --secrets
BUNDLE` with an id prefix and verify the learner's weights with the bundle's key. A second host B with the
same prefix is refused; the table host B prints is the learner's, number for number."""

import re
import subprocess
import sys
import time
from pathlib import Path

from common.bus import ZenohOptions
from common.credentials import Secrets
from services.lab.launcher.cluster import Cluster
from services.learner.dataset import SegmentStore
from services.learner.run import format_summary, read_metrics
from zenoh_helpers import free_port

ROOT = Path(__file__).parent.parent
LFI = [sys.executable, "-m", "services.cli"]
BUDGET = ["--iterations", "2", "--minutes-per-iteration", "0.2", "--bc-minutes", "0.2", "--bc-steps", "4", "--train-steps", "3"]


def up(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([*LFI, "up", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, **kw)


def test_the_multi_host_recipe_runs_as_written_on_two_loopback_routers(tmp_path):
    a_local, b_local = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    a_lan = f"tls/127.0.0.1:{free_port()}"
    made = subprocess.run([*LFI, "credentials", "--run", "r1", "--runs-dir", str(tmp_path / "a"), "host-b-0", "host-b-1", "--bundle", "host-b"],
                          capture_output=True, text=True, cwd=ROOT)  # fmt: skip
    assert made.returncode == 0, made.stderr
    secrets = Secrets(tmp_path / "a" / "r1" / "secrets")
    bundle = str(secrets.root / "bundles" / "host-b")  # what host B is handed (scp -rp)
    # the bundle carries the run's weights public key, made with the key pair the learner will sign with
    assert Secrets(Path(bundle)).weights_key.read_bytes() == (tmp_path / "a" / "r1" / "signing" / "weights.pub").read_bytes()
    login = {user: ("--credentials", str(secrets.credentials_file(user))) for user in ("learner", "overseer", "monitor")}
    with Cluster("r1", tmp_path / "a" / "logs") as host_a, Cluster("r1", tmp_path / "b" / "logs") as host_b:
        # host A: its router listens on loopback and, over TLS, on "the LAN" (here a second loopback port)
        host_a.start("router", "router", "--secrets", str(secrets.root), "--listen", a_local, "--listen", a_lan, stop_last=True)
        host_a.join(ZenohOptions(connect=[a_local], credentials=login["monitor"][1]), router="router")
        host_a.start("learner", "learner", "--run", "r1", "--min-actors", "2", "--connect", a_local, *login["learner"], "--runs-dir", str(tmp_path / "a"),
                     "--scenario", "racetrack", *BUDGET, token=("learner", "main"))  # fmt: skip
        host_a.start("overseer", "overseer", "--run", "r1", "--connect", a_local, *login["overseer"], token=("overseer", "sim"))
        # host B: its own router, meshed with host A's over TLS, with the bundle
        host_b.start("router", "router", "--secrets", bundle, "--listen", b_local, "--connect", a_lan, stop_last=True)
        actors = up("--connect", b_local, "--run", "r1", "--actors", "2", "--id-prefix", "host-b", "--scenario", "racetrack", "--runs-dir", str(tmp_path / "b"),
                    "--secrets", bundle)  # fmt: skip
        again = None
        try:
            host_a.wait_on_bus(["learner", "overseer"], timeout=120)
            deadline = time.monotonic() + 120
            while not re.search(r"actor host-b-1 joined", host_a.log("learner")) or not re.search(r"actor host-b-0 joined", host_a.log("learner")):
                assert time.monotonic() < deadline and actors.poll() is None, host_a.log("learner")[-2000:]
                time.sleep(0.1)
            again = up("--connect", b_local, "--run", "r1", "--actors", "1", "--id-prefix", "host-b", "--runs-dir", str(tmp_path / "b2"), "--secrets", bundle)
            _, refused = again.communicate(timeout=120)
            out, err = actors.communicate(timeout=240)
        finally:
            for p in (actors, again):
                if p is not None and p.poll() is None:
                    p.kill()
        assert again.returncode == 2 and "actor ids already on the bus in run r1: host-b-0; choose another --id-prefix" in refused
        assert actors.returncode == 0, err[-3000:]
        assert host_a.wait("learner", 60) == 0
    lines = read_metrics(tmp_path / "a" / "r1" / "metrics.jsonl")
    assert [line["iteration"] for line in lines] == [0, 1] and all(line["actors"] == 2 for line in lines)
    assert out[out.index("iter | version") :].strip() == format_summary(lines)  # host B's table, from the bus, is the learner's
    assert re.search(r"^up: iter 1 drive · .* \| last phase: host-b-0 [\d.]+ steps/s, \d+ takeovers; host-b-1 ", out, re.M)
    with SegmentStore(tmp_path / "a" / "r1" / "dataset") as store:
        assert {s.actor_id for s in store.segments()} == {"host-b-0", "host-b-1"}
    seeds = [re.search(r"seed (\d+)\)", (tmp_path / "b" / "r1" / "logs" / f"actor-{i}.log").read_text()).group(1) for i in range(2)]
    assert len(set(seeds)) == 2 and "0" not in seeds and "1" not in seeds  # hashed from the ids, not 0 and 1 as on every host
    assert "up: 2 services on the bus" in err and "\x1b" not in out + err
    for i in range(2):  # each drove the learner's signed versions, verified with the bundle's key
        log = (tmp_path / "b" / "r1" / "logs" / f"actor-{i}.log").read_text()
        assert f"public key {bundle}/weights.pub" in log and "now driving version 1" in log and "refused" not in log
