"""`lfi up` (and `deploy/up.sh`, which calls it): a whole run on this machine, started, watched and stopped.

It starts a Zenoh router, the learner, the overseer, the monitor and N actors as
processes (`services.lab.launcher.cluster.Cluster`, logs in ``runs/<run>/logs/<service>.log``),
waits until each is on the bus, then follows the run there (`services.lab.launcher.progress`):
live on a terminal, one line per phase elsewhere. When the learner has finished it
stops the rest and prints the per-iteration table (from ``runs/<run>/metrics.jsonl``).
A service that crashes on the way is restarted, with a line on the terminal (the learner
with ``--resume``; at most ``--restarts`` times within ``--restart-window``:
services/lab/launcher/supervise.py); one that dies otherwise, or crashes again past that, is named
with the tail of its log and the run stops with a non-zero status; Ctrl-C or TERM stops
every process it started.

With ``--connect ENDPOINT`` it starts only actors, joined to that router (another
host's learner runs the schedule; ``--run`` names its run). Their ids are
``<id-prefix>-<i>`` (default prefix: this host's name), refused if already on the bus,
and their seeds derive from the ids, so hosts neither collide nor drive the same
worlds. Before anything starts, the run's weights signing key pair is made
(``runs/<run>/signing/``, `common.signing`: the actors verify the learner's weights
with its public key, ``--weights-key``) and, unless ``--insecure`` (which says so
loudly), its secrets (``runs/<run>/secrets/``, `services.lab.launcher.credentials`): the router
enforces them and each service logs in as its own user (``--credentials``). With
``--connect``, ``--secrets`` names the bundle the learner's host made for this one
(`lfi credentials --bundle`), which carries that public key too. Settings are
`UpSettings`, each one option: the launcher's own and the learner's (the experiment
and its schedule, services/learner/settings.py), which the learner is handed as
``runs/<run>/config.toml``; the overseer and the actors get the few they need as
options, from the same values::

    lfi up --actors 2 --scenario racetrack --iterations 2
    lfi up --connect tcp/127.0.0.1:7447 --run r1 --actors 2 --id-prefix host-b --secrets ~/lfi-r1
"""

from __future__ import annotations

import dataclasses
import json
import re
import signal
import socket
import sys
import time
import zlib
from dataclasses import dataclass, field
from datetime import datetime
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from common import keys
from common.acl import LEARNER as LEARNER_USER
from common.acl import MONITOR, OVERSEER
from common.backends import BackendName, SimulatorName
from common.bank import TestBank
from common.bus import BusSettings
from common.credentials import SECRETS_NAME, Secrets
from common.settings import ADVANCED, BUS, CONFIG_NAME, RUN, dump, flag, only, panel, without
from services.learner.settings import ExperimentSettings, LearnerServiceSettings, refuse_on_the_bus

if TYPE_CHECKING:
    from services.lab.launcher.cluster import Cluster
    from services.lab.launcher.progress import PlainView, ProgressFeed, RichView, RunProgress
    from services.lab.launcher.supervise import Supervisor


class Viewer(StrEnum):
    none = "none"
    """Only the recording, runs/<run>/monitor.rrd."""
    spawn = "spawn"
    """A viewer window on this machine."""
    serve = "serve"
    """A web viewer; its address is printed."""


SEED_SPREAD = 100_000
"""With --connect, actor seeds are spread over this many values by a hash of the id (one iteration's range of episode seeds)."""


@dataclass
class UpSettings:
    """A bounded experiment on this machine, or (--connect) actors for another host's run."""

    actors: int = field(default=2, metadata=panel(RUN))
    """Actors to start on this machine (the learner waits for this many)."""
    learner: LearnerServiceSettings = field(
        default_factory=lambda: LearnerServiceSettings(experiment=ExperimentSettings()), metadata=without("min_actors", "bus")
    )
    """What the learner runs: the experiment and its schedule (the file handed to it, runs/<run>/config.toml)."""
    port: int = field(default=7447, metadata=panel(BUS))
    """Port of the router started on 127.0.0.1."""
    viewer: Viewer = field(default=Viewer.none, metadata=panel(RUN))
    """Live Rerun viewer besides runs/<run>/monitor.rrd: none, spawn (a window) or serve (a web viewer; its address is printed)."""
    connect: str | None = field(default=None, metadata=panel(BUS))
    """Start only actors, joined to this router, e.g. tcp/HOST:7447 (another host runs the learner)."""
    id_prefix: str | None = field(default=None, metadata=panel(ADVANCED))
    """Actor ids are <id-prefix>-<i>; default car or truck, or with --connect <this host's name>-car (truck)."""
    secrets: str | None = field(default=None, metadata=panel(BUS))
    """The run's secrets folder (default <runs-dir>/<run>/secrets, made if missing); with --connect, the bundle the learner's host made for this one."""
    insecure: bool = field(default=False, metadata=panel(BUS))
    """Run the bus with no authentication, access control or encryption (anyone who reaches the router can steer the run); says so loudly."""
    weights_key: str | None = field(default=None, metadata=panel(BUS))
    """The learner's public key the actors verify weights with (default <runs-dir>/<run>/signing/weights.pub, made here
    for a local run; with --connect, the weights.pub of the --secrets bundle)."""
    restarts: int = field(default=3, metadata=panel(ADVANCED))
    """A service that crashes is restarted (the learner with --resume), at most this many times within --restart-window; 0: a crash ends the run."""
    restart_window_s: float = field(default=300.0, metadata=flag("restart-window") | panel(ADVANCED))
    """The window of --restarts, s: one more crash within it is a crash loop and ends the run."""
    bank: TestBank = field(
        default_factory=lambda: TestBank(episodes=2, episode_seconds=60.0),
        metadata=only(renamed={"episodes": "bank-episodes", "episode_seconds": "bank-seconds"}) | panel(ADVANCED),
    )
    """After the run, each version and the reference drivers on the fixed test bank (a small one: `lfi evaluate` has
    the full bank), its numbers in the table: its episodes (0: none) and their length; the learner keeps every version's checkpoint for it."""

    def __post_init__(self):
        if self.actors < 1:
            raise ValueError("--actors must be at least 1")
        refuse_on_the_bus(self.experiment.collect)
        if self.experiment.backend not in tuple(SimulatorName):
            raise ValueError(
                f"--backend {self.experiment.backend}: lfi up starts simulated actors ({', '.join(SimulatorName)}); "
                "a real truck joins with lfi actor --backend truck"
            )
        if not 0 < self.port < 65536:
            raise ValueError(f"--port {self.port} is not a TCP port")
        if self.restarts < 0 or not self.restart_window_s > 0:
            raise ValueError("--restarts must be >= 0 and --restart-window > 0")
        if self.id_prefix is not None:
            keys.validate_name(self.id_prefix, "--id-prefix")
        if self.connect is not None:
            if not re.fullmatch(r"[a-z0-9]+/\S+", self.connect):
                raise ValueError(f"--connect {self.connect!r} is not a Zenoh endpoint such as tcp/HOST:7447")
            if self.experiment.run is None:
                raise ValueError("--connect joins another host's run: name it with --run")
            if self.viewer != Viewer.none:
                raise ValueError("--viewer needs the monitor, and --connect starts only actors (run the monitor beside the learner)")
        if self.secrets is not None and self.insecure:
            raise ValueError("--secrets and --insecure: choose one")

    def rebase(self) -> UpSettings:
        """The defaults for the experiment's backend (its overseer profile, as `ExperimentSettings.rebase`)."""
        base = UpSettings()
        return dataclasses.replace(base, learner=self.learner.rebase(base.learner))

    @property
    def experiment(self) -> ExperimentSettings:
        return self.learner.experiment

    @property
    def run(self) -> str:
        return str(self.experiment.run)

    @property
    def vehicle(self) -> str:
        """The vehicle kind: names the actors and picks the overseer's profile."""
        return "car" if self.experiment.backend == BackendName.highway else "truck"

    @property
    def endpoint(self) -> str:
        """The router every service here joins: ours on 127.0.0.1, or the other host's."""
        return self.connect or f"tcp/127.0.0.1:{self.port}"

    @property
    def run_dir(self) -> Path:
        return self.experiment.run_dir

    def resolved(self) -> UpSettings:
        """The settings with the run name and id prefix filled in."""
        e = self.experiment
        run = e.run or f"{e.world_name}-{e.policy}-{e.collect}-{datetime.now():%Y%m%d-%H%M%S}"
        prefix = self.id_prefix or (self.vehicle if self.connect is None else f"{host_name()}-{self.vehicle}")
        learner = dataclasses.replace(self.learner, experiment=dataclasses.replace(e, run=run))
        secrets = self.secrets or (None if self.insecure or self.connect else str(Path(e.runs_dir) / run / SECRETS_NAME))
        return dataclasses.replace(self, learner=learner, id_prefix=prefix, secrets=secrets)

    def credentials(self, user: str) -> str | None:
        """The credentials file ``user`` logs in with (None: --insecure)."""
        return None if self.secrets is None else str(Secrets(Path(self.secrets)).credentials_file(user))

    def actor_ids(self) -> list[str]:
        return [f"{self.id_prefix}-{i}" for i in range(self.actors)]


def host_name() -> str:
    """This host's name as one key chunk (its first label, lower case, anything odd made a dash)."""
    name = re.sub(r"[^a-z0-9_-]+", "-", socket.gethostname().split(".")[0].lower()).strip("-")
    return name or "host"


# -- what to start ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Planned:
    """One service to start: its name (and log file), the `lfi` arguments, its liveliness token (a router has none)."""

    name: str
    args: tuple[str, ...]
    token: tuple[str, str] | None


def actor_seed(s: UpSettings, i: int, ident: str) -> int:
    """Actor i's seed: seed + i on this machine (as ever); joined to another host's run, spread by a hash of the id."""
    return s.experiment.seed + (i if s.connect is None else zlib.crc32(ident.encode()) % SEED_SPREAD)


def learner_settings(s: UpSettings) -> LearnerServiceSettings:
    """What the learner of a resolved `UpSettings` runs: its settings, waiting for our actors, on our router; with a test
    bank, keeping every version's checkpoint (the bank scores them after the run)."""
    learner = s.learner
    if s.bank.episodes > 0:
        e = learner.experiment
        kept = max(e.learner.checkpoints_kept, e.iterations + 1)
        learner = dataclasses.replace(learner, experiment=dataclasses.replace(e, learner=dataclasses.replace(e.learner, checkpoints_kept=kept)))
    return dataclasses.replace(learner, min_actors=s.actors, bus=BusSettings(connect=[s.endpoint], credentials=s.credentials(LEARNER_USER)))


def config_path(s: UpSettings) -> Path:
    """The file that hands the learner its settings (it writes its resolved settings back there)."""
    return s.run_dir / CONFIG_NAME


def weights_key(s: UpSettings) -> Path:
    """The public key the actors are handed (`common.signing`): given, the bundle's (--connect), or the run's own."""
    from common.signing import public_key_path

    if s.weights_key:
        return Path(s.weights_key)
    if s.connect is not None and s.secrets is not None:
        return Secrets(Path(s.secrets)).weights_key
    return public_key_path(s.run_dir)


def plan(s: UpSettings) -> list[Planned]:
    """The services of a resolved `UpSettings`, in starting order (router first, when there is one).

    The learner reads its settings from `config_path(s)` (`write_learner_config`); the
    other services get the few they need as options, from the same values."""
    e = s.experiment
    run = ("--run", s.run, "--connect", s.endpoint)

    def login(user: str) -> tuple[str, ...]:
        path = s.credentials(user)
        return () if path is None else ("--credentials", path)

    out = []
    if s.connect is None:
        security = ("--insecure",) if s.secrets is None else ("--secrets", s.secrets)
        out.append(Planned("router", ("router", "--listen", s.endpoint, *security), None))
        out.append(Planned("learner", ("learner", "--config", str(config_path(s)), *run), ("learner", "main")))
        overseer = ("--profile", s.vehicle, "--delay", str(e.overseer.delay.seconds), "--jitter", str(e.overseer.delay.jitter), "--seed", str(e.seed))
        out.append(Planned("overseer", ("overseer", *run, *login(OVERSEER), *overseer), ("overseer", "sim")))
        out.append(Planned("monitor", ("monitor", *run, *login(MONITOR), "--runs-dir", e.runs_dir, "--viewer", str(s.viewer)), ("monitor", "main")))
    world = ("--scenario", str(e.world.scenario), *(("--traffic", str(e.world.traffic)) if e.world.traffic is not None else ()))
    for i, ident in enumerate(s.actor_ids()):
        out.append(Planned(f"actor-{i}", (
            "actor", *run, *login(ident), "--id", ident, "--seed", str(actor_seed(s, i, ident)), "--backend", str(e.backend), *world,
            "--truck-scenario", str(e.truck_scenario), "--policy", str(e.policy), "--encoder", str(e.learner.model.encoder), "--runs-dir", e.runs_dir,
            "--weights-key", str(weights_key(s)),
        ), ("actor", ident)))  # fmt: skip
    return out


def write_learner_config(s: UpSettings) -> Path:
    """Write the learner's settings where `plan` tells it to read them."""
    path = config_path(s)
    path.parent.mkdir(parents=True, exist_ok=True)
    dump(learner_settings(s), path)
    return path


# -- running it ---------------------------------------------------------------------------------


class Interrupted(Exception):
    """SIGINT or SIGTERM reached the launcher."""


class CollisionError(RuntimeError):
    """An actor id this launcher would start is already on the bus in that run, or our router's port is taken."""


def check_port_free(port: int) -> None:
    """CollisionError naming who holds `port` on 127.0.0.1 (for an lfi router, its run), before our router fails on it."""
    from common.process import describe_port_holder

    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the router binds: a closed run's TIME_WAIT is no holder
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            raise CollisionError(describe_port_holder(port)) from None


def say(message: str) -> None:
    print(f"up: {message}", file=sys.stderr, flush=True)


def up_command(settings: UpSettings) -> None:
    """Start a router, the learner, the overseer, the monitor and N actors; follow a bounded experiment live; print the per-iteration table.

    With --connect, start only actors, joined to another host's router and run. Ctrl-C or TERM stops every process started here.
    """
    # Here, not at the top: `lfi --help` stays instant without numpy, zenoh and rich.
    from common.credentials import CredentialsError
    from services.lab.launcher.cluster import Cluster, ServiceDied
    from services.lab.launcher.progress import RunProgress

    s = settings.resolved()
    stopping = False

    def on_signal(signum, _frame):
        nonlocal stopping
        if not stopping:  # once stopping, more signals change nothing: the grace period is short
            stopping = True
            raise Interrupted

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    cluster = Cluster(s.run, s.run_dir / "logs", grace_s=5.0)
    progress = RunProgress(None if s.connect else s.experiment.iterations)
    code = 0
    try:
        try:
            follow(cluster, s, progress)
        finally:
            stopping = True
    except Interrupted:
        say("stopping everything")
        code = 130
    except ServiceDied as e:
        say(str(e))
        code = e.returncode if e.returncode > 0 else 1
    except CollisionError as e:
        say(str(e))
        code = 2
    except TimeoutError as e:
        say(str(e))
        code = 1
    except CredentialsError as e:
        say(str(e))
        code = 2
    finally:
        cluster.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if code == 0:
        print_results(s, progress)
    raise typer.Exit(code)


def bank_scores(s: UpSettings, lines: list[dict]) -> tuple[list[dict], dict[str, dict]]:
    """The run's versions and the reference drivers on the test bank (`--bank-episodes`), after the run; the
    versions' scores are also written beside metrics.jsonl (bank.jsonl).

    Both cores are free once the run has stopped: the reference drivers not kept yet score in
    a child process (`lfi evaluate --driver … --json`, one after the other) while this one
    scores the versions, so the wait is about the longer of the two, not their sum."""
    from concurrent.futures import ThreadPoolExecutor

    from services.lab.experiments.evaluate import keep_references, missing_references, reference_scores, run_settings, score_versions

    bank, runs_dir, run = s.bank, Path(s.experiment.runs_dir), run_settings(s.run_dir)
    say(f"scoring {len(lines)} versions and the reference drivers on the test bank ({bank.episodes} episodes of {bank.episode_seconds:g} s)")
    missing = missing_references(run, bank, runs_dir)
    with ThreadPoolExecutor(1) as pool:
        apart = pool.submit(score_references_apart, s.run_dir, bank, [str(d) for d in missing])
        scored = score_versions(s.run_dir, bank, lines, say=say)
        keep_references(run, bank, runs_dir, apart.result())
    references = reference_scores(run, bank, runs_dir, say=say)  # scores here any a child could not
    (s.run_dir / "bank.jsonl").write_text("".join(json.dumps(line) + "\n" for line in scored))
    return scored, references


def score_references_apart(run_dir: Path, bank: TestBank, drivers: list[str]) -> dict[str, dict]:
    """Each reference driver in `drivers` scored on `bank` for the run in `run_dir` by its own `lfi evaluate` process:
    driver -> {"episodes", "pooled"} (JSON on the child's stdout); a driver whose process failed is left out, with a line saying why."""
    import subprocess

    from services.lab.launcher.cluster import child_environment, lfi_command

    scores = {}
    for driver in drivers:
        say(f"scoring the reference driver {driver} on the test bank (in a second process)")
        command = [*lfi_command(), "evaluate", str(run_dir), "--driver", driver, "--json"]
        command += ["--episodes", str(bank.episodes), "--episode-seconds", str(bank.episode_seconds)]
        done = subprocess.run(command, capture_output=True, text=True, env=child_environment(), check=False)
        try:
            out = json.loads(done.stdout.strip().splitlines()[-1])
            scores[driver] = {"episodes": out["episodes"], "pooled": out["pooled"]}
        except (IndexError, ValueError, KeyError):
            tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
            say(f"the reference driver {driver}: its process failed (exit {done.returncode}: {tail}); scoring it here")
    return scores


def follow(c: Cluster, s: UpSettings, progress: RunProgress) -> None:
    """Start the plan, wait for it on the bus, show its progress until the run is over."""
    from common.bus import ZenohOptions
    from services.lab.launcher.progress import PlainView, ProgressFeed, RichView
    from services.lab.launcher.supervise import Supervisor

    planned = plan(s)
    prepare_security(s)
    supervisor = Supervisor(c, {p.name: p for p in planned}, restarts=s.restarts, window_s=s.restart_window_s, say=say, run_dir=s.run_dir)
    if s.connect is None:
        from common.signing import ensure_key_pair

        write_learner_config(s)
        ensure_key_pair(s.run_dir)  # before any actor asks for the public key; the learner signs with it
        check_port_free(s.port)
        start(c, planned[0])
        planned = planned[1:]
    session = c.join(ZenohOptions(connect=[s.endpoint], credentials=s.credentials(MONITOR)), router=None if s.connect else "router")
    if s.connect is not None:
        if not weights_key(s).is_file():
            say(f"no learner public key at {weights_key(s)}: the actors refuse every weights message until it is there (copy it from the learner's host)")
        ours = {p.token for p in planned}
        taken = sorted(ident for role, ident in c.present() if (role, ident) in ours)
        if taken:
            raise CollisionError(f"actor ids already on the bus in run {s.run}: {', '.join(taken)}; choose another --id-prefix")
    feed = ProgressFeed(session, s.run, progress)
    try:
        for p in planned:
            start(c, p)
        c.wait_on_bus([p.name for p in planned], timeout=300)
        say(f"{len(planned)} services on the bus ({s.endpoint}, run {s.run})")
        with RichView(progress) if sys.stdout.isatty() else PlainView(progress) as view:
            watch(c, s, feed, view, supervisor)
    finally:
        feed.close()


def prepare_security(s: UpSettings) -> None:
    """Make or complete the run's secrets (here), or check that the bundle holds our actors (--connect); say so loudly if --insecure."""
    from common.credentials import CredentialsError
    from services.lab.launcher.credentials import make_secrets
    from services.router import warn_insecure

    if s.secrets is None and s.connect is not None and not s.insecure:
        raise CredentialsError("--connect joins a secured run: give --secrets DIR (the bundle `lfi credentials --bundle` made for this host) or --insecure")
    if s.secrets is None:
        warn_insecure(s.endpoint)
        return
    if s.connect is None:
        make_secrets(s.run, Path(s.secrets), s.actor_ids())
        say(f"secured: users, access control and certificates in {s.secrets}")
        return
    bundle = Secrets(Path(s.secrets))
    missing = [u for u in (MONITOR, *s.actor_ids()) if not bundle.credentials_file(u).exists()]
    if missing:
        raise CredentialsError(
            f"{bundle.root} holds no credentials for {', '.join(missing)}: on the learner's host, "
            f"`lfi credentials --run {s.run} {' '.join(s.actor_ids())} --bundle NAME` and copy that bundle here"
        )


def start(c: Cluster, p: Planned) -> None:
    proc = c.start(p.name, *p.args, token=p.token, stop_last=p.token is None)
    say(f"{p.name} (pid {proc.pid}) -> {c.logs / (p.name + '.log')}")


def watch(c: Cluster, s: UpSettings, feed: ProgressFeed, view: PlainView | RichView, supervisor: Supervisor) -> None:
    """Until the run is over: the learner finished (or, with --connect, every actor did); a crash is restarted
    (`services.lab.launcher.supervise.Supervisor`), any other death, or a crash loop, raises `ServiceDied`."""
    actors = {f"actor-{i}" for i in range(s.actors)}
    finished: set[str] = set()
    while True:
        feed.poll()
        for name, code in c.exited():
            if code == 0 and (name == "learner" or name in actors):
                finished.add(name)
                if name in actors and feed.progress.phase[1] != "done":  # e-stopped: the run goes on without it
                    say(f"{name} ended before the run did")
            else:
                supervisor.restart(name, code)
        feed.progress.alive = {ident for role, ident in c.alive if role == "actor"}
        view.update()
        if "learner" in finished or (s.connect is not None and actors <= finished):
            feed.poll()
            view.update()
            return
        time.sleep(0.1)


def print_results(s: UpSettings, progress: RunProgress) -> None:
    """The per-iteration table: from metrics.jsonl here (each version scored on the test bank, the reference drivers
    under it), or as the other host's learner published it."""
    from services.lab.experiments.evaluate import format_references
    from services.learner.run import format_summary, read_metrics

    if s.connect is None:
        path = s.run_dir / "metrics.jsonl"
        lines, references = read_metrics(path), None
        if s.bank.episodes > 0 and lines:
            lines, references = bank_scores(s, lines)
        print(format_summary(lines), flush=True)
        if references:
            print(format_references(references), flush=True)
        print(f"results: {path}", file=sys.stderr, flush=True)
    elif progress.lines:
        print(format_summary([progress.lines[i] for i in sorted(progress.lines)]), flush=True)
