"""A chaos run: kill -9 of the router, the overseer, the learner, an actor and the monitor,
each ``--kills`` times at random moments of one bounded `lfi up` run, and what it cost.

The run is `deploy/up.sh` with the settings below (its supervision restarts whatever is
killed; ``--restarts`` is raised so that the kills are no crash loop). The kills begin
once iteration 1 drives and come in a seeded random order, each ``--gap`` seconds
(uniformly drawn) after the previous service was back on the bus; the actor killed is
drawn once, and dies every time. Afterwards it checks what the run must keep:

- every iteration's metrics line is there;
- 0 segments lost and 0 duplicated: the distinct segment ids the actors spooled (every
  ``spooled segment`` line of every incarnation's log) = the distinct ids in the data
  set = the records physically in its log file; the actors' spools are empty;
- and it prints each kill's restart time (kill to the launcher's "restarted it" line) and
  its outage: kill to the service's liveliness token on the bus again (for the router:
  every service's token, each client having reconnected); with ``--baseline``, also the
  wall time of a run of the same settings without kills (a comparison that only means
  something on an otherwise idle machine), and each iteration's drive time.

Usage::

    python tools/chaos.py                       # ~10 min on 2 cores, under runs/chaos/
    python tools/chaos.py --baseline --seed 3   # first the same run without kills

Exit status 0 when every check holds, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "tests"), str(ROOT)]

from common.acl import MONITOR  # noqa: E402
from common.bus import AliveEvent, ZenohOptions, open_session, watch_alive  # noqa: E402
from common.credentials import Secrets  # noqa: E402
from factories import log_records  # noqa: E402
from services.learner.dataset import SegmentStore  # noqa: E402
from up_process import UpProcess  # noqa: E402
from zenoh_helpers import free_port  # noqa: E402

SERVICES = ("router", "overseer", "learner", "actor", "monitor")
TOKENS = {
    "learner": ("learner", "main"),
    "overseer": ("overseer", "sim"),
    "monitor": ("monitor", "main"),
    "actor-0": ("actor", "car-0"),
    "actor-1": ("actor", "car-1"),
}
"""Each service's liveliness token (`lfi up`'s names; the router has none)."""
BACK_TIMEOUT_S = 60.0
SPOOLED = re.compile(r"spooled segment (\S+) \(")
ITERATIONS = 8
RUN_ARGS = (
    "--actors", "2", "--scenario", "racetrack", "--iterations", str(ITERATIONS), "--minutes-per-iteration", "1.5",
    "--bc-minutes", "0.5", "--bc-steps", "100", "--train-steps", "100",
)  # fmt: skip


def wait_for_text(path: Path, text: str, timeout: float, up: UpProcess) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and up.p.poll() is None:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        time.sleep(0.1)
    return False


def kill_plan(kills: int, actors: int, rng: random.Random) -> list[str]:
    """The services to kill, in a random order: each of `SERVICES` `kills` times (one actor, drawn, every time)."""
    actor = f"actor-{rng.randrange(actors)}"
    plan = [actor if name == "actor" else name for name in SERVICES for _ in range(kills)]
    rng.shuffle(plan)
    return plan


class Tokens:
    """The run's liveliness tokens as the launcher sees them, with when each last came up (monotonic s)."""

    def __init__(self, run_dir: Path, port: int):
        options = ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"], credentials=str(Secrets(run_dir / "secrets").credentials_file(MONITOR)))
        self._session_cm = open_session(options)
        self.session = self._session_cm.__enter__()
        self.up_at: dict[tuple[str, str], float] = {}
        self.alive: set[tuple[str, str]] = set()
        self._lock = threading.Lock()
        self._watch = watch_alive(self.session, run_dir.name, self._on_event)

    def _on_event(self, e: AliveEvent) -> None:
        with self._lock:
            token = (e.role, e.ident)
            if e.alive:
                self.alive.add(token)
                self.up_at[token] = time.monotonic()
            else:
                self.alive.discard(token)

    def back_after(self, tokens: list[tuple[str, str]], since: float, timeout: float) -> float | None:
        """Seconds from ``since`` until every token in ``tokens`` is alive and came up after ``since``; None on timeout."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if all(t in self.alive and self.up_at.get(t, 0.0) > since for t in tokens):
                    return max(self.up_at[t] for t in tokens) - since
            time.sleep(0.01)
        return None

    def close(self) -> None:
        self._watch.close()
        self._session_cm.__exit__(None, None, None)


def audit(run: Path, iterations: int) -> dict:
    """What the run kept: its iterations, the spooled, stored and recorded segments."""
    spooled: list[str] = []
    for log in sorted((run / "logs").glob("actor-*.log")):
        spooled += SPOOLED.findall(log.read_text(errors="replace"))
    with SegmentStore(run / "dataset") as store:
        stored = [seg.segment_id for seg in store.segments()]
    metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    left = sorted(str(p.relative_to(run)) for p in (run / "spool").rglob("*.seg"))
    out = {
        "iterations": [m["iteration"] for m in metrics],
        "drive_s": [round(m.get("drive_s") or 0.0, 1) for m in metrics],
        "segments_added": sum(m.get("segments_added", 0) for m in metrics),
        "spooled_lines": len(spooled),
        "spooled_unique": len(set(spooled)),
        "stored_unique": len(set(stored)),
        "log_records": log_records(run / "dataset"),
        "lost": sorted(set(spooled) - set(stored)),
        "unknown": sorted(set(stored) - set(spooled)),
        "left_in_spool": left,
        # An id spooled again (an actor restarted mid-phase drives it again from its seed) whose content
        # differs from the stored one's: the learner keeps the first and says so.
        "resent_different": (run / "logs" / "learner.log").read_text(errors="replace").count("re-sent with different content"),
    }
    out["ok"] = (
        out["iterations"] == list(range(iterations))
        and out["spooled_unique"] == out["stored_unique"] == out["log_records"] > 0
        and not out["lost"]
        and not out["unknown"]
        and not left
    )
    return out


def run_once(runs_dir: Path, run: str, kills: int, gap: tuple[float, float], seed: int, timeout: float) -> dict:
    rng = random.Random(seed)
    plan = kill_plan(kills, 2, rng)
    # Room for every kill of one service inside the window, and one more.
    port = free_port()
    up = UpProcess(runs_dir, run, port, "--restarts", str(kills + 1), *RUN_ARGS, echo=True)
    done: list[dict] = []
    tokens: Tokens | None = None
    try:
        if plan and not wait_for_text(runs_dir / run / "logs" / "actor-0.log", "iteration 1: drive for", 300, up):
            raise RuntimeError("the run did not reach iteration 1")
        if plan:
            tokens = Tokens(runs_dir / run, port)
        for name in plan:
            time.sleep(rng.uniform(*gap))
            if up.p.poll() is not None:
                raise RuntimeError(f"the run ended before all kills ({len(done)} of {len(plan)} done)")
            pattern = rf"^up: {name} was killed by SIGKILL; restarted it"
            before = up.count(pattern)
            killed = time.monotonic()
            os.kill(up.pid(name), signal.SIGKILL)
            if not up.wait_for_count(pattern, before + 1, 60):
                raise RuntimeError(f"{name} was not restarted within 60 s")
            restart_s = time.monotonic() - killed
            assert tokens is not None
            # Back: its token up again (the router's restart: every service's, each client having reconnected).
            back = tokens.back_after(list(TOKENS.values()) if name == "router" else [TOKENS[name]], killed, BACK_TIMEOUT_S)
            done.append(
                {"service": name, "at_s": round(killed - up.started, 1), "restart_s": round(restart_s, 2), "back_s": None if back is None else round(back, 2)}
            )
            print(f"chaos: killed {name} at {killed - up.started:.1f} s; restarted after {restart_s:.2f} s, back on the bus after {_secs(back)}", flush=True)
        up.p.wait(timeout=timeout)
    finally:
        if tokens is not None:
            tokens.close()
        up.close()
    return {"run": run, "returncode": up.p.returncode, "wall_s": round(time.monotonic() - up.started, 1), "kills": done, **audit(runs_dir / run, ITERATIONS)}


def _secs(x: float | None) -> str:
    return f"> {BACK_TIMEOUT_S:.0f} s (not seen)" if x is None else f"{x:.2f} s"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--kills", type=int, default=3, help="kills of each service (default 3)")
    p.add_argument("--gap", type=float, nargs=2, default=(4.0, 12.0), metavar=("MIN", "MAX"), help="seconds between a restart and the next kill (default 4 12)")
    p.add_argument("--seed", type=int, default=0, help="seed of the kill order, the gaps and the actors killed")
    p.add_argument("--baseline", action="store_true", help="first the same run without kills, for the outages' cost in wall time")
    p.add_argument("--runs-dir", type=Path, default=ROOT / "runs" / "chaos")
    p.add_argument("--timeout", type=float, default=1200.0, help="seconds the run may take after the last kill")
    a = p.parse_args()
    a.runs_dir.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    results = []
    if a.baseline:
        results.append(run_once(a.runs_dir, f"baseline-{stamp}", 0, tuple(a.gap), a.seed, a.timeout))
    results.append(run_once(a.runs_dir, f"chaos-{stamp}", a.kills, tuple(a.gap), a.seed, a.timeout))
    (a.runs_dir / f"summary-{stamp}.json").write_text(json.dumps(results, indent=2))
    print()
    for r in results:
        print(f"{r['run']}: exit {r['returncode']}, wall {r['wall_s']:.1f} s, {len(r['kills'])} kills, iterations {r['iterations']} (drive s {r['drive_s']})")
        print(
            f"  segments: spooled {r['spooled_unique']} distinct ({r['spooled_lines']} spool writes), stored {r['stored_unique']}, "
            f"records in the log {r['log_records']}; ids spooled again with other content {r['resent_different']}; "
            f"lost {len(r['lost'])}, unknown {len(r['unknown'])}, left in spools {len(r['left_in_spool'])}: "
            + ("OK" if r["ok"] and r["returncode"] == 0 else "FAILED")
        )
        for name in sorted({k["service"] for k in r["kills"]}):
            kills = [k for k in r["kills"] if k["service"] == name]
            print(
                f"  {name}: killed {len(kills)}x at "
                + ", ".join(f"{k['at_s']:.0f}" for k in kills)
                + " s; restarted after "
                + ", ".join(f"{k['restart_s']:.2f}" for k in kills)
                + " s; back on the bus after "
                + ", ".join(_secs(k["back_s"]) for k in kills)
            )
    if a.baseline:
        print(f"outages' cost: {results[1]['wall_s'] - results[0]['wall_s']:+.1f} s of wall time over {len(results[1]['kills'])} kills")
    return 0 if all(r["ok"] and r["returncode"] == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
