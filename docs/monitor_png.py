"""Make docs/monitor.png: a real recording through the monitor's logic, then a screenshot of the viewer.

Two vehicles drive one simulated minute each on the highway with the zero policy under
the delayed overseer (`services.actor.rollout.rollout`); every step becomes the state
and verdict messages an actor and the overseer would publish (through the real codec),
and the pure `Monitor` writes them to runs/docs-highway/monitor.rrd on a wall clock that runs with
simulated time. The learner panel replays runs/smoke2/metrics.jsonl when it exists.
Then the Rerun viewer, under Xvfb, loads the file with its default blueprint and
takes the screenshot::

    .venv/bin/python docs/monitor_png.py     # writes runs/docs-highway/monitor.rrd
    # the viewer needs Vulkan: apt-get install xvfb mesa-vulkan-drivers (lavapipe; llvmpipe's GL lacks R32Float)
    WGPU_BACKEND=vulkan xvfb-run -a -s "-screen 0 1600x1000x24" .venv/bin/rerun runs/docs-highway/monitor.rrd \
        --bind 127.0.0.1 --window-size 1600x1000 --screenshot-to docs/monitor.png
"""

from __future__ import annotations

import heapq
import json
import logging
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.codec import decode_metrics, decode_state, decode_verdict, encode_metrics, encode_state, encode_verdict
from services.actor.highway import WorldSettings
from services.actor.rollout import RolloutSettings, rollout
from services.monitor.monitor import Monitor, ViewerSettings, open_recording

log = logging.getLogger("monitor_png")
T0 = 1_767_225_600.0  # 2026-01-01 00:00 UTC: a fixed wall clock start, so the file is the same every time


def drive(actor_id: str, seed: int, minutes: float) -> list[tuple[float, str, bytes]]:
    """(wall, kind, payload) of every state and verdict of one vehicle."""
    events: list[tuple[float, str, bytes]] = []
    clock = {"offset": 0.0, "last": 0.0, "episode": -1, "driver": 0}

    def on_step(info):
        f, verdict = info["features"], info["verdict"]
        if f.step == 0:  # a new episode: its sim_time starts again at 0
            clock["offset"] += clock["last"]
            clock["episode"] += 1
            clock["driver"] = 0
        clock["last"] = f.sim_time
        wall = T0 + clock["offset"] + f.sim_time
        episode = seed * 1000 + clock["episode"]
        events.append((wall, "state", encode_state(actor_id, episode, f, {}, policy_version=0, driver=clock["driver"])))
        v = type(verdict)(episode, verdict.step, verdict.takeover, verdict.danger, verdict.action)
        events.append((wall + 1e-3, "verdict", encode_verdict(actor_id, v)))
        clock["driver"] = int(verdict.takeover)

    metrics = rollout(RolloutSettings(world=WorldSettings(scenario="highway", seed=seed), policy="zero", minutes=minutes), on_step=on_step)
    log.info("%s: %d steps, %d takeovers", actor_id, len(events) // 2, metrics.takeovers)
    return events


def learner_events() -> list[tuple[float, str, bytes]]:
    path = ROOT / "runs" / "smoke2" / "metrics.jsonl"
    if not path.exists():
        return []
    out = []
    for i, line in enumerate(path.read_text().splitlines()):
        m = json.loads(line)
        values = {f"losses/{k}": v for k, v in m["losses"].items()}
        values.update({"losses/d_plus": m["d_plus"], "losses/d_minus": m["d_minus"], "learner/version": m["policy_version"], "iteration": m["iteration"]})
        values.update({f"lag/{k}": v for k, v in m["policy_lag"].items()})
        out.append((T0 + 30.0 * (i + 1), "metrics", encode_metrics("learner", "main", values)))
    return out


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    events = list(heapq.merge(drive("car-0", 0, 1.0), drive("car-1", 1, 1.0), learner_events()))
    rrd = ROOT / "runs" / "docs-highway" / "monitor.rrd"
    recording = open_recording("docs-highway", rrd, ViewerSettings("none"))
    monitor = Monitor(recording.stream)
    for role, ident in (("actor", "car-0"), ("actor", "car-1"), ("overseer", "sim"), ("learner", "main"), ("monitor", "main")):
        monitor.on_alive(role, ident, True, T0)
    settings = monitor.settings
    next_flush, next_stats = T0, T0
    for wall, kind, payload in events:
        if kind == "state":
            monitor.on_state(decode_state(payload), wall)
        elif kind == "verdict":
            monitor.on_verdict(*decode_verdict(payload), wall)
        else:
            monitor.on_metrics(decode_metrics(payload), wall)
        if wall >= next_flush:  # at the service's cadence
            monitor.flush(wall)
            next_flush = wall + settings.flush_every_s
        if wall >= next_stats:
            monitor.log_stats(wall, dropped=0, received=monitor.counters.states + monitor.counters.verdicts + monitor.counters.metrics)
            next_stats = wall + settings.stats_every_s
    monitor.close(events[-1][0])
    recording.close()
    log.info("wrote %s: %d states, %d verdicts", rrd, monitor.counters.states, monitor.counters.verdicts)


if __name__ == "__main__":
    main()
