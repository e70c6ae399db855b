"""`lfi bench`: what the distributed system costs, measured against one process in the same run.

Prints one table per measurement (numbers go into docs/benchmarks.md):

1. actor steps/s through the full stack (router, overseer process, lockstep verdicts,
   policy inference, telemetry, segments shipped to a learner) against the same
   `DrivingEnv` stepping with the same policy inference and the in-process overseer
   and backtracker in one process (the ratio is the cost the bus adds), per scenario;
2. weight propagation: learner put → swapped in every actor, p50/p99 ms, for the real
   model size, with 1 and 4 actor processes, float32 on the wire and bfloat16
   (``--weights-bf16``), and the CPU one actor spends per version (on its loop);
3. verdict round trip (state put → verdict received) p50/p99 ms, from (1)'s actors;
4. ingest throughput: frames per second acknowledged durable, one shipper to the learner's
   ingest server and data set; and a learner waiting idle, its wake-ups per second (its
   voluntary context switches: the loop sleeps until something arrives);
5. aggregate steps/s with 1, 2 and 4 actors;
6. actor steps/s with and without a monitor subscribed to everything;
7. the codec: µs per decode and encode, and MB/s, of a step's state, a 100-step segment
   of 84x84 frames and the sub-goal model's weights.
8. training samples/s per policy and trunk, fp32 against bf16 in the same run
   (`services.learner.throughput`), on the CPU or a GPU;
9. the async schedule's takeover-to-weights latency: a real async cluster of two actors
   with the learner's defaults (but a shorter behaviour cloning) drives ``--async-seconds``;
   for every takeover whose weights reached both actors meanwhile, p50/p90/max of the
   total and its parts (common/latency.py).

10. one verdict round trip traced at each hand-off (services/lab/proofs/rtt_trace.py).

Every ratio (stack, scaling, monitor, the weights' bfloat16 against float32) is measured
in ``--rounds`` alternating rounds (A, B, A, B ...) within the run and printed as the
median of the per-round ratios with their min-max, led by ``unstable`` or ``not
separable`` when the rounds say so (services/lab/proofs/rounds.py): a shared machine
drifts between rounds, not within one. The first line says the CPU and the flags that
decide training's speed.

Everything runs on this machine over loopback, with real processes where the system has
them. The policy is an untrained sub-goal network (inference costs the same).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import typer

from common import latency
from common.options import settings_command
from common.policy_kind import PolicyKind
from common.settings import flag
from common.world import Scenario
from services.lab.proofs.rounds import ratio_stats

ROOT = Path(__file__).resolve().parents[3]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# -- the machine -------------------------------------------------------------------------------

TRAINING_FLAGS = ("amx_tile", "amx_bf16", "avx512_bf16", "avx512f", "avx2")
"""CPU flags that decide how fast training runs: AMX and AVX-512 BF16 make bf16 pay (`--precision auto`), AVX-512F and AVX2 the fp32 kernels."""


def cpu_summary(cpuinfo: str, cores: int | None) -> dict:
    """The model name, core count and which of `TRAINING_FLAGS` the first processor of /proc/cpuinfo's text has."""
    model, flags = "unknown", set[str]()
    for line in cpuinfo.splitlines():
        name, _, value = line.partition(":")
        name = name.strip()
        if name == "model name" and model == "unknown":
            model = value.strip()
        elif name == "flags" and not flags:
            flags = set(value.split())
    return {"model": model, "cores": cores, "flags": {f: f in flags for f in TRAINING_FLAGS}}


def cpu_line(summary: dict) -> str:
    flags = ", ".join(f"{f} {'yes' if there else 'no'}" for f, there in summary["flags"].items())
    return f"cpu: {summary['model']}, {summary['cores']} cores; {flags}"


def _this_cpu() -> dict:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    return cpu_summary(text, os.cpu_count())


# -- 0: the world alone ------------------------------------------------------------------------


def env_steps_per_s(scenario: str, steps: int = 600) -> float:
    """DrivingEnv steps/s with the expert driving (frames rendered, features computed)."""
    from common.world import WorldSettings
    from services.actor.highway import DrivingEnv
    from services.overseer.expert import Expert

    env, expert = DrivingEnv(WorldSettings(scenario=Scenario(scenario), seed=0)), Expert()
    _, info = env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, info = env.step(expert.act(info["features"]))
        if terminated or truncated:
            _, info = env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


# -- 1, 3, 5: actors through the full stack -------------------------------------------------


def in_process_steps_per_s(scenario: str, minutes: float) -> float:
    """The serial mode: env + inference + in-process overseer + backtracker, no bus."""
    from common.collection import BacktrackSettings
    from common.models import ModelSettings
    from common.weights import to_named_tensors
    from common.world import WorldSettings
    from services.actor.actor import Actor, LocalOverseerLink
    from services.actor.backtracker import Backtracker
    from services.actor.highway import highway_vehicle
    from services.actor.policies import LearnedPolicy
    from services.overseer.overseer import Overseer

    policy = LearnedPolicy(ModelSettings(policy=PolicyKind.subgoal))
    policy.update(to_named_tensors(policy.model, 0))
    policy.track_subgoals(5)  # the same inference as an actor on the bus: ψ, φ̂_k, π and φ for the live distance
    vehicle = highway_vehicle(WorldSettings(scenario=Scenario(scenario), seed=100000))
    actor = Actor("bench", vehicle, policy, LocalOverseerLink(Overseer(), "bench"), [Backtracker(BacktrackSettings(), lambda seg: None, "bench")])
    start = time.perf_counter()
    metrics = actor.run(minutes * 60)
    elapsed = time.perf_counter() - start
    vehicle.disconnect()
    return metrics.steps / elapsed


def _secured_bus(c, d: Path, ids: list[str], on_metrics) -> tuple[list[str], Callable[[str], list[str]]]:
    """The bus as a run has it, for a bench cluster `c` in `d`: a secured router with users for `ids`, and
    `on_metrics` subscribed to every metrics key (as the monitor). Returns the services' common options and
    ``login(user)``, their --credentials option."""
    from common import keys
    from common.bus import ZenohOptions
    from services.lab.launcher.credentials import make_secrets

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    secrets = make_secrets("bench", d / "secrets", ids)

    def login(user: str) -> list[str]:
        return ["--credentials", str(secrets.credentials_file(user))]

    c.start("router", "router", "--listen", endpoint, "--secrets", str(secrets.root), stop_last=True)
    joined = c.join(ZenohOptions(connect=[endpoint], credentials=login("monitor")[1]), router="router")
    joined.declare_subscriber(keys.all_metrics("bench"), on_metrics)
    return ["--run", "bench", "--connect", endpoint], login


def cluster_drive(scenario: str, actors: int, minutes: float, monitor: bool = False) -> dict:
    """A real cluster drives one sync iteration; per-actor steps/s and verdict round trips as each actor put them on the bus."""
    from common.codec import CodecError, decode_metrics
    from services.lab.launcher.cluster import Cluster

    drives: dict[str, dict] = {}

    def on_metrics(sample) -> None:  # on a Zenoh thread: one dict write
        try:
            m = decode_metrics(sample.payload.to_bytes())
        except CodecError:
            return
        v = m.values
        if m.role == "actor" and (v.get("iteration"), v.get("phase"), v.get("drive/done")) == (0, "drive", 1):
            drives[m.id] = v

    ids = [f"car-{i}" for i in range(actors)]
    with tempfile.TemporaryDirectory() as d, Cluster("bench", Path(d) / "logs", cwd=ROOT) as c:
        common, login = _secured_bus(c, Path(d), ids, on_metrics)
        c.start(
            "learner", "learner", *common, "--runs-dir", d, "--scenario", scenario, "--iterations", "1",
            "--minutes-per-iteration", str(minutes), "--bc-minutes", "0.05", "--bc-steps", "1",
            "--min-actors", str(actors), "--threads", "1", *login("learner"),
        )  # fmt: skip
        c.start("overseer", "overseer", *common, *login("overseer"))
        if monitor:
            c.start("monitor", "monitor", *common, "--runs-dir", d, *login("monitor"))
        for i, ident in enumerate(ids):
            c.start(f"actor-{i}", "actor", *common, *login(ident), "--runs-dir", d, "--id", ident, "--seed", str(i), "--scenario", scenario)
        if c.wait("learner", 600) != 0:
            raise c.died("learner")
        deadline = time.monotonic() + 10  # each actor put its drive before its report, so it is on its way
        while len(drives) < actors and time.monotonic() < deadline:
            time.sleep(0.05)
        for i, ident in enumerate(ids):
            if ident not in drives:
                raise RuntimeError(f"actor-{i} did not report its drive:\n{c.tail(f'actor-{i}', 30)}")
    out = [
        {
            "steps": v["drive/steps"],
            "seconds": v["drive/wall_s"],
            "steps_per_s": v["drive/steps_per_s"],
            "rtt_p50_ms": v["verdict/rtt_p50_ms"],
            "rtt_p99_ms": v["verdict/rtt_p99_ms"],
        }
        for v in (drives[ident] for ident in ids)
    ]
    return {"actors": out, "aggregate_steps_per_s": sum(a["steps"] for a in out) / max(a["seconds"] for a in out)}


# -- 4: the learner asleep -----------------------------------------------------------------


def context_switches(pid: int) -> dict[str, int]:
    """Voluntary context switches of process ``pid``: its main thread's, and all its threads' together (/proc)."""

    def switches(status: Path) -> int:
        for line in status.read_text().splitlines():
            if line.startswith("voluntary_ctxt_switches:"):
                return int(line.split()[1])
        return 0

    tasks = Path(f"/proc/{pid}/task")
    return {"main": switches(Path(f"/proc/{pid}/status")), "all": sum(switches(t / "status") for t in tasks.iterdir() if (t / "status").exists())}


def idle_wakeups(seconds: float = 10.0) -> dict:
    """A learner waiting for its first actor (nothing arrives): its voluntary context switches per second over ``seconds``,
    the main thread's (the loop) and all its threads' (Zenoh's too), after it is on the bus."""
    from services.lab.launcher.cluster import Cluster

    with tempfile.TemporaryDirectory() as d, Cluster("bench", Path(d) / "logs", cwd=ROOT) as c:
        common, login = _secured_bus(c, Path(d), ["car-0"], lambda sample: None)
        proc = c.start("learner", "learner", *common, "--runs-dir", d, "--min-actors", "1", "--threads", "1", *login("learner"), token=("learner", "main"))
        c.wait_on_bus(["learner"])
        time.sleep(2.0)  # past its start-up
        before, t0 = context_switches(proc.pid), time.monotonic()
        time.sleep(seconds)
        after, elapsed = context_switches(proc.pid), time.monotonic() - t0
    return {"seconds": elapsed, **{f"{k}_per_s": (after[k] - before[k]) / elapsed for k in before}}


# -- 9: takeover-to-weights latency, async ---------------------------------------------------

ASYNC_ACTORS = 2
"""Actors of the async latency cluster: as many as `lfi up` starts."""
ASYNC_WARM_UP = ("--bc-minutes", "1", "--bc-steps", "100")
"""The latency cluster's behaviour cloning: a policy past its first steps in a bench's time (the defaults take minutes here)."""


def async_latency(scenario: str, seconds: float, learner_options: list[str]) -> dict:
    """A real async cluster (router, learner, overseer, `ASYNC_ACTORS` actors; the learner's defaults but a
    shorter behaviour cloning, `ASYNC_WARM_UP`, and `learner_options`): the latency of every takeover of its first `seconds`
    of async driving that reached every actor's weights by then (common/latency.py), joined from the
    events the services put on their metrics keys."""
    from common.codec import CodecError, decode_metrics
    from services.lab.launcher.cluster import Cluster

    events: list[latency.Event] = []
    trained = [0]  # the learner's gradient steps, as its counters last said

    def on_metrics(sample) -> None:  # on a Zenoh thread: decode and append
        try:
            m = decode_metrics(sample.payload.to_bytes())
        except CodecError:
            return
        event = latency.parse(m.role, m.id, m.values)
        if event is not None:
            events.append(event)
        steps = m.values.get("learner/gradient_steps")
        if m.role == "learner" and isinstance(steps, int):
            trained[0] = steps

    ids = [f"car-{i}" for i in range(ASYNC_ACTORS)]
    with tempfile.TemporaryDirectory() as d, Cluster("bench", Path(d) / "logs", cwd=ROOT) as c:
        common, login = _secured_bus(c, Path(d), ids, on_metrics)
        c.start(
            "learner", "learner", *common, "--runs-dir", d, "--scenario", scenario, "--schedule", "async", "--iterations", "1000000",
            *ASYNC_WARM_UP, "--min-actors", str(ASYNC_ACTORS), *login("learner"), *learner_options,
        )  # fmt: skip
        c.start("overseer", "overseer", *common, *login("overseer"))
        for i, ident in enumerate(ids):
            c.start(f"actor-{i}", "actor", *common, *login(ident), "--runs-dir", d, "--id", ident, "--seed", str(i), "--scenario", scenario)
        _until(c, lambda: any(isinstance(e, latency.Published) for e in events), 600, "version 0")  # the async schedule starts with it
        start, steps_before = time.monotonic(), trained[0]
        _until(c, lambda: time.monotonic() - start >= seconds, seconds + 60, "the end")
        taken, steps = list(events), trained[0] - steps_before
    latencies, pending = latency.join(taken, ids)
    versions = {e.version for e in taken if isinstance(e, latency.Published)}
    records = [dataclasses.asdict(t) for t in latencies]
    return {
        "seconds": seconds, "takeovers": len(latencies), "pending": pending, "versions": len(versions), "steps_per_s": steps / seconds,
        **latency.summarize(latencies), "records": records,
    }  # fmt: skip


def _until(c, done, timeout: float, what: str) -> None:
    """Wait for `done()`; raise if a service of `c` ends first or `timeout` passes."""
    deadline = time.monotonic() + timeout
    while not done():
        for name, _ in c.exited():
            raise c.died(name)
        if time.monotonic() > deadline:
            raise TimeoutError(f"async latency: no {what} in {timeout:.0f} s:\n{c.tail('learner', 30)}")
        time.sleep(0.2)


# -- 2: weight propagation -------------------------------------------------------------------


def weight_probe(endpoint: str, run: str, versions: int, key_path: str) -> None:
    """An actor's weight path alone: subscribe, swap in between 1 ms 'steps', print when each version landed and the CPU
    its subscriber spent on it (opening it off the loop: copy, signature, decode, tensor checks, probe; taking it on the loop)."""
    from common.bus import ZenohOptions, open_session
    from common.models import ModelSettings
    from services.actor.policies import LearnedPolicy
    from services.actor.weight_subscriber import WeightSubscriber

    policy = LearnedPolicy(ModelSettings(policy=PolicyKind.subgoal))
    with open_session(ZenohOptions(connect=[endpoint], gossip=False)) as session:
        sub = WeightSubscriber(session, run, "subgoal", key_path=key_path, policy=policy)
        print("ready", flush=True)
        opened, taken = 0.0, 0.0
        while policy.version < versions - 1:
            if sub.update(policy):
                cpu = {"open_ms": 1e3 * (sub.open_cpu_s - opened), "update_ms": 1e3 * (sub.update_cpu_s - taken)}
                opened, taken = sub.open_cpu_s, sub.update_cpu_s
                print(json.dumps({"version": policy.version, "t": time.time(), **cpu}), flush=True)
            time.sleep(0.001)
        sub.close()


WIRES = ("float32", "bfloat16")


def wire_of(version: int, per_round: int) -> str:
    """The wire of ``version`` in `weight_propagation`'s sequence: version 0 warms up (float32); then each round puts
    ``per_round`` versions of each wire, float32 first in even rounds and bfloat16 first in odd ones."""
    if version == 0:
        return "float32"
    r, i = divmod(version - 1, 2 * per_round)
    first = WIRES[r % 2]
    return first if i < per_round else WIRES[1 - r % 2]


def weight_propagation(actors: int, rounds: int = 3, per_round: int = 4) -> dict:
    """Sign and put versions 0.3 s apart to ``actors`` probe processes, float32 and bfloat16 in alternating rounds
    (`wire_of`); per wire the latency of each version to the last actor (p50/p99) and the CPU per version in one actor
    (median); the per-round ratio of bfloat16's median latency to float32's."""
    import torch

    from common import keys
    from common.bus import ZenohOptions, open_session, put_reliable
    from common.codec import encode_weights
    from common.models import ModelSettings, build_model
    from common.signing import WeightsSigner, public_key_path
    from common.weights import fingerprint, to_named_tensors
    from services.router import run_router

    versions = 1 + 2 * rounds * per_round
    port = _free_port()
    endpoint, stop, ready = f"tcp/127.0.0.1:{port}", threading.Event(), threading.Event()
    router = threading.Thread(target=run_router, args=([endpoint], None, stop), kwargs={"ready": ready, "secrets": None}, daemon=True)
    router.start()
    ready.wait(10)
    env = dict(os.environ)
    env.pop("SDL_VIDEODRIVER", None)
    keys_dir = tempfile.TemporaryDirectory()
    signer, key = WeightsSigner.for_run(keys_dir.name, "wbench"), str(public_key_path(keys_dir.name))
    probes = [
        subprocess.Popen(
            [sys.executable, "-c", f"from services.lab.proofs.bench import weight_probe; weight_probe({endpoint!r}, 'wbench', {versions}, {key!r})"],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
            cwd=ROOT,
        )
        for _ in range(actors)
    ]
    try:
        for p in probes:
            assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        model = build_model(ModelSettings(policy=PolicyKind.subgoal))
        put_at, size = {}, {}
        with open_session(ZenohOptions(connect=[endpoint], gossip=False)) as session:
            time.sleep(0.5)
            for v in range(versions):
                with torch.no_grad():
                    for param in model.parameters():
                        param.add_(0.001)
                wire = wire_of(v, per_round)
                data = signer.sign(encode_weights(to_named_tensors(model, v, bf16=wire == "bfloat16"), "subgoal", fingerprint(model)))
                size[wire] = len(data)
                put_at[v] = time.time()
                put_reliable(session, keys.learner_weights("wbench"), data)
                time.sleep(0.3)
        landed: dict[int, list[dict]] = {}
        for p in probes:
            printed, _ = p.communicate(timeout=60)
            for line in printed.splitlines():
                if line.startswith("{"):
                    r = json.loads(line)
                    landed.setdefault(r["version"], []).append(r)
        complete = {v: rs for v, rs in landed.items() if len(rs) == actors and v > 0}  # version 0 warms up
        latency_ms = {v: 1e3 * (max(r["t"] for r in rs) - put_at[v]) for v, rs in complete.items()}
        out: dict = {"actors": actors, "rounds": rounds, "versions": len(complete)}
        for wire in WIRES:
            mine = [v for v in complete if wire_of(v, per_round) == wire]
            cpu = [r["open_ms"] + r["update_ms"] for v in mine for r in complete[v]]
            out[wire] = {
                "versions": len(mine),
                "mb": size[wire] / 1e6,
                "p50_ms": latency.percentile([latency_ms[v] for v in mine], 0.5),
                "p99_ms": latency.percentile([latency_ms[v] for v in mine], 0.99),
                "cpu_ms": latency.percentile(cpu, 0.5),
                "loop_cpu_ms": latency.percentile([r["update_ms"] for v in mine for r in complete[v]], 0.5),
            }

        def round_p50(wire: str, r: int) -> float:
            return latency.percentile([ms for v, ms in latency_ms.items() if wire_of(v, per_round) == wire and (v - 1) // (2 * per_round) == r], 0.5)

        by_round = {wire: [round_p50(wire, r) for r in range(rounds)] for wire in WIRES}
        ratio = ratio_stats(by_round["float32"], by_round["bfloat16"])
        out["ratio"], out["ratio_text"] = ratio.as_dict(), ratio.text()
        return out
    finally:
        for p in probes:
            if p.poll() is None:
                p.kill()
        keys_dir.cleanup()
        stop.set()
        router.join(10)


# -- 4: ingest throughput ----------------------------------------------------------------------


def ingest_throughput(segments: int = 60, steps: int = 100) -> dict:
    import numpy as np

    from common.bus import ZenohOptions, open_session
    from common.segment import Segment
    from services.actor.shipper import SegmentShipper
    from services.learner.dataset import SegmentStore
    from services.learner.ingest import IngestServer
    from services.router import run_router

    port = _free_port()
    endpoint, stop, ready = f"tcp/127.0.0.1:{port}", threading.Event(), threading.Event()
    router = threading.Thread(target=run_router, args=([endpoint], None, stop), kwargs={"ready": ready, "secrets": None}, daemon=True)
    router.start()
    ready.wait(10)
    rng = np.random.default_rng(0)

    def segment(i: int) -> Segment:
        n = steps
        return Segment(
            segment_id=f"bench/{i}/0",
            actor_id="bench",
            episode=i,
            mode="lbb",
            stack=4,
            steps=np.arange(n, dtype=np.int64),
            frames=rng.integers(0, 256, (3 + n, 84, 84), dtype=np.uint8),
            speed=np.full(n, 10, np.float32),
            command=np.zeros(n, np.int8),
            action=np.zeros((n, 2), np.float32),
            label=np.zeros((n, 2), np.float32),
            labelled=np.ones(n, bool),
            backtracked=np.zeros(n, bool),
            driver=np.ones(n, np.uint8),
            policy_version=np.zeros(n, np.int64),
            sim_time=np.arange(n) * 0.2,
            distance=np.arange(n) * 2.0,
        )

    batch = [segment(i) for i in range(segments)]
    options = ZenohOptions(connect=[endpoint], gossip=False)
    with tempfile.TemporaryDirectory() as d, open_session(options) as learner_session, open_session(options) as actor_session:
        store = SegmentStore(Path(d) / "dataset")
        server = IngestServer(learner_session, "ibench")
        done = threading.Event()

        def serve():
            while not done.is_set():
                server.serve_pending(store, timeout=0.05)

        worker = threading.Thread(target=serve, daemon=True)
        worker.start()
        shipper = SegmentShipper(actor_session, "ibench", Path(d) / "spool", actor_id="bench")
        start = time.perf_counter()
        for seg in batch:
            shipper.ship(seg)
        ok = shipper.wait_empty(timeout=300)
        elapsed = time.perf_counter() - start
        shipper.close()
        done.set()
        worker.join(10)
        server.close()
        stored = len(store)
        store.close()
    stop.set()
    router.join(10)
    if not ok:
        raise RuntimeError("ingest benchmark: segments left unacknowledged")
    return {"segments": stored, "frames": segments * steps, "seconds": elapsed, "frames_per_s": segments * steps / elapsed}


# -- 7: the codec ------------------------------------------------------------------------------


def codec_times(repeats: int = 50) -> dict:
    """Median µs per decode and encode of a per-step state and the two big messages; only the codec's public functions, so any version runs it."""
    import dataclasses
    import functools

    import numpy as np

    from common.codec import decode_segment, decode_state, decode_weights, encode_segment, encode_state, encode_weights
    from common.driving import Features
    from common.models import ModelSettings, build_model
    from common.segment import Segment
    from common.weights import fingerprint, to_named_tensors

    rng = np.random.default_rng(0)
    n, stack = 100, 4
    labelled = np.ones(n, bool)
    segment = Segment(
        segment_id="car-0/3/400", actor_id="car-0", episode=3, mode="lbb", stack=stack,
        steps=np.arange(400, 400 + n, dtype=np.int64), frames=rng.integers(0, 256, (stack - 1 + n, 84, 84), dtype=np.uint8),
        speed=rng.uniform(0, 30, n).astype(np.float32), command=rng.integers(0, 3, n).astype(np.int8),
        action=np.stack([rng.uniform(-1, 1, n), rng.integers(0, 2, n)], 1).astype(np.float32),
        label=np.stack([rng.uniform(-1, 1, n), rng.integers(0, 2, n)], 1).astype(np.float32),
        labelled=labelled, backtracked=labelled & (rng.random(n) < 0.3), driver=rng.integers(0, 2, n).astype(np.uint8),
        policy_version=np.full(n, 4, np.int64), sim_time=np.arange(n) * 0.1, distance=np.arange(n) * 2.0,
    )  # fmt: skip
    model = build_model(ModelSettings(policy=PolicyKind.subgoal))
    named, fp = to_named_tensors(model, 7), fingerprint(model)
    by_type: dict[Any, Any] = {"int": 3, "float": 1.25, "bool": True}  # keyed by the fields' annotations, strings here
    features = Features(**{f.name: by_type[f.type] for f in dataclasses.fields(Features)})
    cases = {
        "state": (lambda: encode_state("car-0", 3, features, {"subgoal_distance": 0.5}, policy_version=4, driver=0), decode_state),
        "segment": (lambda: encode_segment(segment), decode_segment),
        "weights": (lambda: encode_weights(named, "subgoal", fp), decode_weights),
    }
    out = {}
    for name, (encode, decode) in cases.items():
        data = encode()
        times = {"encode": _median_s(encode, repeats), "decode": _median_s(functools.partial(decode, data), repeats)}
        out[name] = {"bytes": len(data), **{f"{k}_us": 1e6 * t for k, t in times.items()}, **{f"{k}_mb_s": len(data) / t / 1e6 for k, t in times.items()}}
    return out


def _median_s(fn, repeats: int) -> float:
    fn()  # warm: first-call costs are not the codec's
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


# -- the command -----------------------------------------------------------------------------


class BenchPart(enum.StrEnum):
    """One measurement of `lfi bench` (numbered as in the module docstring)."""

    env = "env"
    """(0) the simulators alone."""
    stack = "stack"
    """(1, 3) an actor through the full stack against one process; verdict round trips."""
    weights = "weights"
    """(2) weight propagation."""
    ingest = "ingest"
    """(4) ingest throughput; an idle learner's wake-ups per second."""
    scaling = "scaling"
    """(5) aggregate steps/s with 1, 2 and 4 actors."""
    monitor = "monitor"
    """(6) actor steps/s without and with a monitor."""
    codec = "codec"
    """(7) the codec."""
    train = "train"
    """(8) training samples/s per policy and trunk, fp32 against bf16."""
    async_ = "async"
    """(9) takeover → weights trained on it in every actor, in the async schedule."""
    rtt = "rtt"
    """(10) one verdict round trip traced at each hand-off."""


@dataclass
class BenchSettings:
    """What `lfi bench` measures, and how long."""

    minutes: float = 0.5
    """Simulated minutes each actor drives per measurement (each round of it)."""
    rounds: int = 3
    """Rounds of each ratio's sides, alternating (A, B, A, B ...): stack, weights, scaling, monitor."""
    scenarios: list[Scenario] = field(default_factory=lambda: [Scenario.highway, Scenario.racetrack], metadata=flag("scenario"))
    """Scenarios for (1) (repeatable); (5) and (6) drive the first."""
    out: str | None = None
    """Also write the results as JSON here."""
    parts: list[BenchPart] = field(default_factory=lambda: list(BenchPart), metadata=flag("only"))
    """Run only these parts (repeatable): env, stack, weights, ingest, scaling, monitor, codec, train, async, rtt."""
    device: str = "cpu"
    """train: where the learner trains (cpu, cuda, auto)."""
    seconds: float = 10.0
    """train: timed training per policy and trunk, s."""
    threads: int = 2
    """train: torch CPU threads."""
    load: list[int] = field(default_factory=list)
    """train: also train idle and beside this many busy processes, in alternating rounds (repeatable: --load 1 --load 2)."""
    async_s: float = field(default=120.0, metadata=flag("async-seconds"))
    """async: seconds of async driving measured, from the first version on."""
    publish_every: int | None = None
    """async: the learner's --publish-every (default: its own)."""
    publish_interval_s: float | None = field(default=None, metadata=flag("publish-interval"))
    """async: the learner's --publish-interval, s (default: its own)."""


@settings_command(BenchSettings)
def bench_command(settings: BenchSettings):
    """Measure the cost of the bus: steps/s vs one process, weight propagation, verdict round trip, ingest, scaling; the async takeover-to-weights latency."""
    run_bench(settings)


def run_bench(settings: BenchSettings) -> None:
    """Run the parts `settings` asks for, printing a table for each (and the JSON file, if asked)."""
    from common.logs import setup_logging

    setup_logging("bench", level="WARNING")
    minutes, scenarios, out, parts = settings.minutes, [s.value for s in settings.scenarios], settings.out, set(settings.parts)
    device, seconds, threads = settings.device, settings.seconds, settings.threads
    results: dict = {}
    if settings.rounds < 1:
        typer.echo(f"error: --rounds must be at least 1, got {settings.rounds}", err=True)
        raise typer.Exit(2)
    if "train" in parts:
        _check_train_device(device)
    cpu = _this_cpu()
    results["cpu"] = cpu
    typer.echo(cpu_line(cpu) + "\n")
    if "env" in parts:
        typer.echo("(0) simulators alone: steps/s, expert driving, 84x84x4 frames rendered")
        typer.echo("world | steps/s")
        for scenario in ("highway", "racetrack"):
            rate = env_steps_per_s(scenario)
            results[f"env/{scenario}"] = rate
            typer.echo(f"{scenario} | {rate:.1f}")
        from services.lab.proofs.truck_sim_bench import measure_steps_per_second

        truck = measure_steps_per_second(steps=600)
        results["env/truck-sim"] = truck
        typer.echo(f"truck-sim (pybullet, TinyRenderer {truck['render_ms']:.1f} ms/frame) | {truck['steps_per_second']:.1f}")
        typer.echo("")
    rounds = settings.rounds
    if "stack" in parts:
        typer.echo(f"(1) actor steps/s: full stack vs one process, {rounds} alternating rounds; (3) verdict round trip")
        typer.echo("scenario | in-process steps/s | full stack steps/s | ratio, median of the rounds (min-max) | rtt p50 ms | rtt p99 ms")
    for scenario in scenarios if "stack" in parts else ():
        base, full = [], []
        for _ in range(rounds):
            base.append(in_process_steps_per_s(scenario, minutes))
            full.append(cluster_drive(scenario, 1, minutes)["actors"][0])
        ratio = ratio_stats(base, [a["steps_per_s"] for a in full])
        results[f"stack/{scenario}"] = {"in_process": base, "full": full, "ratio": ratio.as_dict()}
        typer.echo(
            f"{scenario} | {_med(base):.1f} | {_med([a['steps_per_s'] for a in full]):.1f} | {ratio.text()} | "
            f"{_med([a['rtt_p50_ms'] for a in full]):.2f} | {_med([a['rtt_p99_ms'] for a in full]):.2f}"
        )
    if "weights" in parts:
        typer.echo(f"\n(2) weight propagation, learner put -> swapped in every actor, float32 and bfloat16 in {rounds} alternating rounds")
        typer.echo("actors | wire | versions | MB | p50 ms | p99 ms | CPU ms per version per actor (on its loop) | bfloat16 / float32 p50")
    for n in (1, 4) if "weights" in parts else ():
        w = weight_propagation(n, rounds=rounds)
        results[f"weights/{n}"] = w
        for wire in WIRES:
            x = w[wire]
            versus = w["ratio_text"] if wire == "bfloat16" else "-"
            cpu_ms = f"{x['cpu_ms']:.1f} ({x['loop_cpu_ms']:.2f})"
            typer.echo(f"{n} | {wire} | {x['versions']} | {x['mb']:.1f} | {x['p50_ms']:.1f} | {x['p99_ms']:.1f} | {cpu_ms} | {versus}")
    if "ingest" in parts:
        typer.echo("\n(4) ingest throughput (100-step segments of 84x84 frames, acknowledged after fsync)")
        i = ingest_throughput()
        results["ingest"] = i
        typer.echo(f"segments {i['segments']} | frames {i['frames']} | {i['seconds']:.2f} s | {i['frames_per_s']:.0f} frames/s")
        w = idle_wakeups(10.0)
        results["ingest/idle"] = w
        typer.echo(
            f"an idle learner (waiting for its first actor), voluntary context switches over 10 s: its loop's thread {w['main_per_s']:.1f}/s, "
            f"all its threads {w['all_per_s']:.1f}/s"
        )
    if "scaling" in parts:
        typer.echo(f"\n(5) aggregate steps/s, {scenarios[0]}, 1, 2 and 4 actors in {rounds} alternating rounds")
        typer.echo("actors | aggregate steps/s | per actor | aggregate / 1 actor's, median of the rounds (min-max)")
        runs: dict[int, list[dict]] = {1: [], 2: [], 4: []}
        for _ in range(rounds):
            for n in runs:
                runs[n].append(cluster_drive(scenarios[0], n, minutes))
        ones = [c["aggregate_steps_per_s"] for c in runs[1]]
        for n, cs in runs.items():
            ratio = ratio_stats(ones, [c["aggregate_steps_per_s"] for c in cs])
            results[f"scaling/{n}"] = {"runs": cs, "ratio": ratio.as_dict()}
            per_actor = [_med([c["actors"][k]["steps_per_s"] for c in cs]) for k in range(n)]
            aggregate = _med([c["aggregate_steps_per_s"] for c in cs])
            typer.echo(f"{n} | {aggregate:.1f} | " + ", ".join(f"{a:.1f}" for a in per_actor) + f" | {ratio.text() if n > 1 else '-'}")
    if "monitor" in parts:
        typer.echo(f"\n(6) actor steps/s without and with a monitor subscribed, 2 actors, {scenarios[0]}, {rounds} alternating rounds")
        typer.echo("monitor | per-actor steps/s | aggregate | with / without, median of the rounds (min-max)")
        runs_m: dict[bool, list[dict]] = {False: [], True: []}
        for _ in range(rounds):
            for with_monitor in runs_m:
                runs_m[with_monitor].append(cluster_drive(scenarios[0], 2, minutes, monitor=with_monitor))
        ratio = ratio_stats([c["aggregate_steps_per_s"] for c in runs_m[False]], [c["aggregate_steps_per_s"] for c in runs_m[True]])
        results["monitor"] = {"without": runs_m[False], "with": runs_m[True], "ratio": ratio.as_dict()}
        for with_monitor, cs in runs_m.items():
            per_actor = [_med([c["actors"][k]["steps_per_s"] for c in cs]) for k in range(2)]
            typer.echo(
                f"{'yes' if with_monitor else 'no'} | " + ", ".join(f"{a:.1f}" for a in per_actor)
                + f" | {_med([c['aggregate_steps_per_s'] for c in cs]):.1f} | {ratio.text() if with_monitor else '-'}"
            )  # fmt: skip
    if "codec" in parts:
        typer.echo("\n(7) codec, median of 50: a step's state, a 100-step segment (84x84 frames, stack 4), the sub-goal model's weights")
        typer.echo("message | bytes | decode µs | decode MB/s | encode µs | encode MB/s")
        for name, t in codec_times().items():
            results[f"codec/{name}"] = t
            typer.echo(f"{name} | {t['bytes']} | {t['decode_us']:.0f} | {t['decode_mb_s']:.0f} | {t['encode_us']:.0f} | {t['encode_mb_s']:.0f}")
    if "train" in parts:
        from services.learner.throughput import HEADER, format_row, train_throughput

        typer.echo(f"\n(8) training samples/s, fp32 against the fast precision in alternating rounds; torch threads: {threads}")
        typer.echo(HEADER)
        for row in train_throughput(device, seconds, threads=threads):
            results[f"train/{row['policy']}/{row['trunk']}"] = row
            typer.echo(format_row(row))
        if settings.load:
            from services.learner.throughput import LOAD_HEADER, format_load_row, train_under_load

            typer.echo("\n(8b) training samples/s idle and beside busy processes (python busy loops, same priority), fp32, alternating rounds")
            typer.echo(LOAD_HEADER)
            for row in train_under_load(settings.load, seconds, threads=threads):
                results[f"train-load/{row['policy']}/{row['load']}"] = row
                typer.echo(format_load_row(row))
    if "async" in parts:
        options = [*(["--publish-every", str(settings.publish_every)] if settings.publish_every is not None else [])]
        options += ["--publish-interval", str(settings.publish_interval_s)] if settings.publish_interval_s is not None else []
        typer.echo(
            f"\n(9) takeover -> weights trained on it swapped in every actor, async schedule, {ASYNC_ACTORS} actors, {scenarios[0]}, {settings.async_s:.0f} s"
        )
        a = async_latency(scenarios[0], settings.async_s, options)
        results["async"] = a
        typer.echo(
            f"learner options: {' '.join(options) or 'its defaults'}; {a['steps_per_s']:.2f} gradient steps/s; {a['versions']} versions; "
            f"{a['takeovers']} takeovers arrived, {a['pending']} on their way"
        )
        typer.echo("part | p50 s | p90 s | max s")
        for name in latency.PARTS:
            q = a[name]
            typer.echo(f"{latency.LABELS[name]} | {q['p50']:.2f} | {q['p90']:.2f} | {q['max']:.2f}")
    if "rtt" in parts:
        from services.lab.proofs.rtt_trace import LABELS, trace

        typer.echo("\n(10) one verdict round trip traced at each hand-off: an actor's link and a real overseer process over a router, 1000 states 20 ms apart")
        typer.echo("leg | p50 ms | p99 ms")
        traced = trace(1000)
        results["rtt"] = traced
        for (start, end), label in LABELS.items():
            leg = traced[f"{start}-{end}"]
            typer.echo(f"{label} | {leg['p50']:.3f} | {leg['p99']:.3f}")
        whole = traced["sent-returned"]
        typer.echo(f"round trip, state put -> verdict in the actor's loop | {whole['p50']:.3f} | {whole['p99']:.3f}")
    if out:
        Path(out).write_text(json.dumps(results, indent=2))


def _med(values: list[float]) -> float:
    """The median of a part's rounds (nearest rank from below, as every percentile here)."""
    return latency.percentile(values, 0.5)


def _check_train_device(device: str) -> None:
    from services.learner.device import DeviceError, resolve_device

    try:
        resolve_device(device)
    except (DeviceError, ValueError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
