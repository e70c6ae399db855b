"""`deploy/up.sh`, the main job, on a tiny budget: it finishes by itself, and TERM leaves nothing running."""

import json
import math
import os
import signal
import subprocess
import time
import tomllib
from pathlib import Path

from zenoh_helpers import free_port

ROOT = Path(__file__).parent.parent


def up(tmp_path, *args):
    env = {k: v for k, v in os.environ.items() if k != "SDL_VIDEODRIVER"}
    port = free_port()
    p = subprocess.Popen(
        ["bash", str(ROOT / "deploy" / "up.sh"), "--runs-dir", str(tmp_path), "--port", str(port), "--run", "tiny", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        start_new_session=True,
    )
    return p, port


def ours(port) -> list[str]:
    """Services still running that were told this test's router port (router, learner, overseer, actors)."""
    out = subprocess.run(["ps", "-eww", "-o", "pid,args"], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if f"127.0.0.1:{port}" in line and "lfi" in line and "up.sh" not in line]


def test_up_runs_a_tiny_experiment_to_completion(tmp_path):
    p, port = up(
        tmp_path,
        "--actors",
        "2",
        "--scenario",
        "racetrack",
        "--iterations",
        "2",
        "--minutes-per-iteration",
        "0.2",
        "--bc-minutes",
        "0.2",
        "--bc-steps",
        "4",
        "--train-steps",
        "3",
        "--bank-episodes",
        "1",
        "--bank-seconds",
        "6",
    )
    try:
        out, _ = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 0, out[-3000:]
    assert "iter | version" in out and "results:" in out
    # every version scored on the (here one 6 s) test bank after the run, the reference drivers under the table
    assert "bank dist m" in out and all(f"reference {d:>12}:" in out for d in ("constant", "expert-brake", "expert"))
    run = tmp_path / "tiny"
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [line["iteration"] for line in lines] == [0, 1] and all(line["actors"] == 2 for line in lines)
    assert {p.name for p in (run / "logs").iterdir()} == {"router.log", "learner.log", "overseer.log", "monitor.log", "actor-0.log", "actor-1.log"}
    assert (run / "checkpoints" / "latest.pt").exists()
    # the learner ran by the file lfi up handed it, and wrote back what it ran with
    config = tomllib.loads((run / "config.toml").read_text())
    assert (config["min_actors"], config["bus"]["connect"], config["experiment"]["run"]) == (2, [f"tcp/127.0.0.1:{port}"], "tiny")
    assert config["experiment"]["learner"]["bc_steps"] == 4 and config["experiment"]["world"]["scenario"] == "racetrack"
    assert ours(port) == []
    # the monitor recorded the real run: both cars' trajectories and the live sub-goal distances
    from rerun.chunk import RrdReader

    distances: dict[str, list[float]] = {}
    paths = set()
    for chunk in RrdReader(run / "monitor.rrd").store().stream():
        path = chunk.entity_path.lstrip("/")
        paths.add(path)
        if path.endswith("/subgoal_distance"):
            values = chunk.to_record_batch().to_pydict().get("Scalars:scalars", [])
            distances.setdefault(path, []).extend(v[0] for v in values if v is not None)
    for car in ("car-0", "car-1"):
        assert f"map/actors/{car}/trajectory" in paths, sorted(paths)
        assert f"cameras/{car}" in paths and f"cameras/{car}/driver" in paths and f"actors/{car}/frames_stored" in paths
        d = distances[f"actors/{car}/subgoal_distance"]
        assert len(d) > 10 and all(math.isfinite(x) and x >= 0 for x in d)
    # the road once (both cars drive the racetrack), segment summaries, and each iteration's metrics
    assert "map/road/racetrack" in paths and "learner/segments" in paths
    assert {"learner/iteration/distance_without_intervention", "learner/iteration/takeovers", "learner/data/frames"} <= paths


def test_term_stops_every_process_it_started(tmp_path):
    p, port = up(tmp_path, "--actors", "1", "--scenario", "racetrack", "--iterations", "50", "--minutes-per-iteration", "5", "--bank-episodes", "0")
    try:
        log = tmp_path / "tiny" / "logs" / "actor-0.log"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and "demonstrate for" not in (log.read_text() if log.exists() else ""):
            time.sleep(0.2)
        assert len(ours(port)) == 5  # router, learner, overseer, monitor, actor
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=60)
        assert "stopping everything" in out
        time.sleep(0.5)
        assert ours(port) == []
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
