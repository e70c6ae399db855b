"""`lfi two-hosts`: a secured run over two network namespaces of this machine, joined by one lossy, slow link.

Host A (namespace ``<prefix>a``, 10.77.0.1) runs a router, the learner and the overseer;
host B (``<prefix>b``, 10.77.0.2) runs a router, meshed with A's over TLS with the bundle
`lfi credentials` makes for it, and the actors, which verify the learner's weights with
the bundle's copy of the run's public key. The link between them delays and drops
packets each way: a veth pair with ``tc netem`` where the kernel has it, else (``--link
wire``, or ``auto`` on a kernel without sch_netem) a pair of tun devices joined by a
thread of this process that holds each packet for the delay and drops the given share,
the same impairment at the IP layer. No address leaves the machine: both namespaces are
private and the link is a point-to-point pair between them. It needs root and
``ip netns``. The run must end with every segment the actors cut stored exactly once::

    sudo .venv/bin/lfi two-hosts --delay-ms 20 --loss-percent 1
    two_hosts: netem link, 20 ms each way, 1% loss: 7 segments cut, 7 stored, 7 unique, 0 left in spools (61 s)
"""

from __future__ import annotations

import contextlib
import fcntl
import heapq
import os
import random
import re
import shutil
import struct
import subprocess
import threading
import time
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import typer

ADDR_A, ADDR_B = "10.77.0.1", "10.77.0.2"
TLS_PORT = 7448
LOCAL = "tcp/127.0.0.1:7447"


class Link(StrEnum):
    auto = "auto"
    """netem if the kernel has it, else wire."""
    netem = "netem"
    """A veth pair, tc netem on both ends."""
    wire = "wire"
    """A tun pair joined by this process, which delays and drops."""


@dataclass
class TwoHostSettings:
    """The link between the two namespaces and the run's budget."""

    delay_ms: float = 20.0
    """One-way delay on the link, each direction (ms)."""
    loss_percent: float = 1.0
    """Packets dropped on the link, each direction (%)."""
    link: Link = Link.auto
    """How the link is made: auto, netem (veth + tc netem) or wire (tun pair + this process)."""
    actors: int = 2
    """Actors on host B."""
    iterations: int = 1
    """Iterations of the run (after behaviour cloning)."""
    minutes_per_iteration: float = 0.2
    """Simulated minutes each actor drives per iteration."""
    workdir: str = "runs/two-hosts"
    """Where the run, its secrets and each host's logs go."""
    prefix: str = "lfi2h"
    """Namespace names are <prefix>a and <prefix>b."""

    def __post_init__(self):
        if self.delay_ms < 0 or not 0 <= self.loss_percent < 100:
            raise ValueError("--delay-ms must be >= 0 and --loss-percent in [0, 100)")
        if self.actors < 1 or self.iterations < 0:
            raise ValueError("--actors must be at least 1 and --iterations at least 0")


class Unavailable(RuntimeError):
    """This machine cannot make two namespaces (not root, no `ip netns`) or the link asked for."""


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, text=True)


def check_machine() -> None:
    """Raise `Unavailable` unless namespaces can be made here."""
    if os.geteuid() != 0:
        raise Unavailable("needs root (network namespaces)")
    if shutil.which("ip") is None:
        raise Unavailable("needs iproute2's `ip` (ip netns)")
    name = f"lfiprobe{os.getpid()}"
    try:
        sh("ip", "netns", "add", name)
    except subprocess.CalledProcessError as e:
        raise Unavailable(f"`ip netns add` fails here: {e.stderr.strip()}") from None
    sh("ip", "netns", "del", name)


def has_netem(ns: str, dev: str) -> bool:
    """Whether this kernel has the netem qdisc (tried on a device of ours)."""
    try:
        sh("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", "delay", "1ms")
    except subprocess.CalledProcessError:
        return False
    sh("ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root")
    return True


# -- the link --------------------------------------------------------------------------------------

TUNSETIFF, IFF_TUN, IFF_NO_PI = 0x400454CA, 0x0001, 0x1000


class Wire:
    """Two tun devices whose packets this process carries across, each held ``delay_s`` and dropped with probability ``loss``."""

    def __init__(self, names: tuple[str, str], delay_s: float, loss: float, seed: int = 0):
        self.fds = [self._open(n) for n in names]
        self.delay_s, self.loss = delay_s, loss
        self.rng = random.Random(seed)
        self.sent = [0, 0]
        self.dropped = [0, 0]
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._carry, args=(i,), daemon=True, name=f"wire-{i}") for i in (0, 1)]

    @staticmethod
    def _open(name: str) -> int:
        fd = os.open("/dev/net/tun", os.O_RDWR)
        fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TUN | IFF_NO_PI))
        return fd

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def _carry(self, i: int) -> None:
        """Packets from device i to the other one, each after the delay; a heap keeps them in due order."""
        src, dst = self.fds[i], self.fds[1 - i]
        due: list[tuple[float, int, bytes]] = []
        ready = threading.Condition()
        threading.Thread(target=self._deliver, args=(dst, due, ready), daemon=True).start()
        n = 0
        while not self._stop.is_set():
            try:
                packet = os.read(src, 1 << 16)
            except OSError:
                return
            if self.rng.random() < self.loss:
                self.dropped[i] += 1
                continue
            with ready:
                n += 1
                heapq.heappush(due, (time.monotonic() + self.delay_s, n, packet))
                ready.notify()
            self.sent[i] += 1

    def _deliver(self, dst: int, due: list, ready: threading.Condition) -> None:
        while not self._stop.is_set():
            with ready:
                while not due and not self._stop.is_set():
                    ready.wait(0.1)
                if not due:
                    continue
                at, _, packet = due[0]
                wait = at - time.monotonic()
                if wait > 0:
                    ready.wait(wait)
                    continue
                heapq.heappop(due)
            with contextlib.suppress(OSError):
                os.write(dst, packet)

    def close(self) -> None:
        self._stop.set()
        for fd in self.fds:
            with contextlib.suppress(OSError):
                os.close(fd)


@dataclass
class Hosts:
    """The two namespaces and the link between them, made by `make_hosts`, undone by `close`."""

    ns: tuple[str, str]
    kind: Link
    wire: Wire | None = None

    def close(self) -> None:
        if self.wire is not None:
            self.wire.close()
        for ns in self.ns:
            with contextlib.suppress(subprocess.CalledProcessError):
                sh("ip", "netns", "del", ns)


def make_hosts(s: TwoHostSettings) -> Hosts:
    """Two namespaces, loopback up in each, joined by a link with the settings' delay and loss."""
    ns = (f"{s.prefix}a", f"{s.prefix}b")
    for n in ns:
        with contextlib.suppress(subprocess.CalledProcessError):
            sh("ip", "netns", "del", n)  # left by a run that was killed
        sh("ip", "netns", "add", n)
        sh("ip", "-n", n, "link", "set", "lo", "up")
    hosts = Hosts(ns, s.link)
    try:
        devs = (f"{s.prefix}0", f"{s.prefix}1")
        if s.link in (Link.auto, Link.netem):
            sh("ip", "link", "add", devs[0], "netns", ns[0], "type", "veth", "peer", "name", devs[1], "netns", ns[1])
            if has_netem(ns[0], devs[0]):
                hosts.kind = Link.netem
                for n, d in zip(ns, devs):
                    sh("ip", "netns", "exec", n, "tc", "qdisc", "add", "dev", d, "root", "netem", "delay", f"{s.delay_ms}ms", "loss", f"{s.loss_percent}%")
            elif s.link == Link.netem:
                raise Unavailable("this kernel has no netem qdisc (CONFIG_NET_SCH_NETEM); use --link wire")
            else:
                sh("ip", "-n", ns[0], "link", "del", devs[0])
        if hosts.kind != Link.netem:
            hosts.kind = Link.wire
            hosts.wire = Wire(devs, s.delay_ms / 1e3, s.loss_percent / 100)
            for n, d in zip(ns, devs):
                sh("ip", "link", "set", d, "netns", n)
            hosts.wire.start()
        for n, d, mine, peer in ((ns[0], devs[0], ADDR_A, ADDR_B), (ns[1], devs[1], ADDR_B, ADDR_A)):
            if hosts.kind == Link.wire:
                sh("ip", "-n", n, "addr", "add", mine, "peer", peer, "dev", d)
            else:
                sh("ip", "-n", n, "addr", "add", f"{mine}/30", "dev", d)
            sh("ip", "-n", n, "link", "set", d, "up")
    except BaseException:
        hosts.close()
        raise
    return hosts


# -- the run ---------------------------------------------------------------------------------------


@dataclass
class Outcome:
    link: Link
    cut: int
    stored: int
    unique: int
    spooled: int
    seconds: float
    packets: tuple[int, int] | None = None
    """The wire's packets carried and dropped, both directions (a netem link: None)."""

    def line(self, s: TwoHostSettings) -> str:
        wire = f"; the wire carried {self.packets[0]} packets and dropped {self.packets[1]}" if self.packets else ""
        return (
            f"two_hosts: {self.link} link, {s.delay_ms:g} ms each way, {s.loss_percent:g}% loss: {self.cut} segments cut, "
            f"{self.stored} stored, {self.unique} unique, {self.spooled} left in spools ({self.seconds:.0f} s{wire})"
        )


def run_two_hosts(s: TwoHostSettings, timeout_s: float = 600.0) -> Outcome:
    """The whole run (see the module docstring); `Unavailable` where this machine cannot make it."""
    from common.credentials import Secrets
    from common.signing import ensure_key_pair
    from services.lab.launcher.cluster import Cluster, lfi_command
    from services.lab.launcher.credentials import make_secrets, write_bundle
    from services.learner.dataset import SegmentStore

    check_machine()
    work = Path(s.workdir).resolve()
    if work.exists():
        shutil.rmtree(work)
    run, actors = "twohosts", [f"host-b-{i}" for i in range(s.actors)]
    secrets = make_secrets(run, work / "a" / run / "secrets", actors, tls_names=[ADDR_A])
    _, public = ensure_key_pair(work / "a" / run)  # the learner's, found again when it starts
    bundle = Secrets(write_bundle(secrets, "host-b", actors, public))
    hosts = make_hosts(s)
    start = time.monotonic()
    host = [Cluster(run, work / h / "logs", command=["ip", "netns", "exec", n, *lfi_command()], grace_s=10.0) for h, n in zip("ab", hosts.ns)]
    try:
        a, b = host
        login = {u: ("--credentials", str(secrets.credentials_file(u))) for u in ("learner", "overseer")}
        minutes = str(s.minutes_per_iteration)
        budget = ["--scenario", "racetrack", "--iterations", str(s.iterations), "--minutes-per-iteration", minutes, "--bc-minutes", minutes]
        budget += ["--bc-steps", "4", "--train-steps", "3"]
        a.start("router", "router", "--secrets", str(secrets.root), "--listen", LOCAL, "--listen", f"tls/{ADDR_A}:{TLS_PORT}", stop_last=True)
        b.start("router", "router", "--secrets", str(bundle.root), "--listen", LOCAL, "--connect", f"tls/{ADDR_A}:{TLS_PORT}", stop_last=True)
        _wait_for_routers(host, 60)
        common = ("--run", run, "--connect", LOCAL)
        a.start("learner", "learner", *common, *login["learner"], "--min-actors", str(s.actors), "--runs-dir", str(work / "a"), *budget)
        a.start("overseer", "overseer", *common, *login["overseer"])
        for i, ident in enumerate(actors):
            b.start(f"actor-{i}", "actor", *common, "--credentials", str(bundle.credentials_file(ident)), "--id", ident, "--seed", str(i),
                    "--scenario", "racetrack", "--policy", "subgoal", "--runs-dir", str(work / "b"), "--weights-key", str(bundle.weights_key))  # fmt: skip
        _wait_for_learner(host, timeout_s)
        for i in range(s.actors):
            b.wait(f"actor-{i}", 60)
        cut = sum(int(n) for i in range(s.actors) for n in re.findall(r"reported \w+ \((\d+) segments\)", b.log(f"actor-{i}")))
        with SegmentStore(work / "a" / run / "dataset", read_only=True) as store:
            ids = [seg.segment_id for seg in store.segments()]
        spooled = sum(1 for _ in (work / "b" / run / "spool").rglob("*.seg"))
        packets = (sum(hosts.wire.sent), sum(hosts.wire.dropped)) if hosts.wire else None
        return Outcome(hosts.kind, cut, len(ids), len(set(ids)), spooled, time.monotonic() - start, packets)
    finally:
        for c in host:
            c.close()
        hosts.close()


def _wait_for_routers(host: list, timeout_s: float) -> None:
    """Until each host's router listens (this process cannot reach a namespace's loopback to ask it): a service
    started before would find no router there and end; a router that dies first, or the timeout, is an error."""
    deadline = time.monotonic() + timeout_s
    while not all("listening on" in c.log("router") for c in host):
        for c in host:
            for name, _ in c.exited():
                raise c.died(name)
        if time.monotonic() > deadline:
            raise TimeoutError(f"the routers did not listen within {timeout_s:.0f} s; see each host's router.log")
        time.sleep(0.1)


def _wait_for_learner(host: list, timeout_s: float) -> None:
    """Until host A's learner ends with 0; a service that dies first, or the timeout, is an error naming it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for c in host:
            for name, code in c.exited():
                if name == "learner" and code == 0:
                    return
                if not name.startswith("actor") or code != 0:
                    raise c.died(name)
        time.sleep(0.2)
    raise TimeoutError(f"the two-host run did not end within {timeout_s:.0f} s; see the logs under each host's folder")


def two_hosts_command(settings: TwoHostSettings) -> None:
    """A secured run over two network namespaces joined by a delayed, lossy link; prints the segments cut and stored."""
    from common.logs import setup_logging

    setup_logging("two-hosts")
    try:
        outcome = run_two_hosts(settings)
    except Unavailable as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(outcome.line(settings))
    if not (outcome.cut == outcome.stored == outcome.unique and outcome.spooled == 0):
        raise typer.Exit(1)
