"""Faults in a real small cluster (separate processes, a real Zenoh router on loopback): nothing hangs, nothing is lost.

- kill -9 of the router mid-drive, then the router started again on its port: every
  session reconnects, the lockstep actors send again the state whose verdict was lost,
  and the run completes with every segment stored exactly once;
- the same for the overseer: a new one answers the states sent again;
- the learner's sync barrier times out with no report at all: it says so, announces the
  phase again (an actor paused past the timeout then drives it), and after its last
  attempt gives up with exit status 3 instead of waiting for ever.
"""

from __future__ import annotations

import json
import re
import signal
import time

from cluster_helpers import Cluster
from common.bus import declare_alive, open_session
from common.process import EXIT_GAVE_UP
from factories import log_records
from services.learner.dataset import SegmentStore

SEED = 5


def learner_args(iterations: int, minutes: float, bc_minutes: float, *extra: str) -> list[str]:
    return [
        "--scenario", "racetrack", "--policy", "subgoal", "--collect", "lbb", "--k", "3", "--seed", str(SEED),
        "--iterations", str(iterations), "--minutes-per-iteration", str(minutes), "--bc-minutes", str(bc_minutes),
        "--bc-steps", "4", "--train-steps", "3", "--batch-size", "8", "--threads", "1", *extra,
    ]  # fmt: skip


def actor_args(actor_id: str, seed: int) -> list[str]:
    return ["--id", actor_id, "--seed", str(seed), "--scenario", "racetrack", "--policy", "subgoal"]


def iterations(run_dir) -> list[int]:
    return [json.loads(line)["iteration"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def assert_nothing_lost_or_doubled(run_dir, actors) -> int:
    """Every segment cut was acknowledged (the spools are empty) and stored once; how many there are."""
    with SegmentStore(run_dir / "dataset") as store:
        ids = [seg.segment_id for seg in store.segments()]
    assert len(ids) == len(set(ids)) == log_records(run_dir / "dataset")
    for actor in actors:
        assert not any((run_dir / "spool" / actor).glob("*.seg")), actor
    return len(ids)


def resends(log: str) -> int:
    return len(re.findall(r"sending its state again", log))


def test_the_router_killed_mid_drive_and_started_again_the_run_completes(tmp_path):
    run = "router-kill"
    with Cluster(tmp_path, run, router_process=True) as c:
        c.start("learner", "learner", *learner_args(3, 0.5, 0.2, "--min-actors", "2"))
        c.start("overseer", "overseer", "--seed", str(SEED))
        c.start("a0", "actor", *actor_args("car-0", 1))
        c.start("a1", "actor", *actor_args("car-1", 2))
        c.wait_for_log("a0", r"iteration 1: drive for", 180)
        time.sleep(0.5)  # mid-drive: in lockstep each actor waits for a verdict almost all the time
        killed = time.monotonic()
        c.kill("router", signal.SIGKILL)
        time.sleep(1.0)
        c.start_router()
        back = time.monotonic()
        assert c.wait("learner", 300) == 0, c.log("learner")[-3000:]
        logs = {name: c.log(name) for name in ("a0", "a1", "learner")}
        assert c.wait("a0", 30) == 0 and c.wait("a1", 30) == 0
    run_dir = c.runs_dir / run
    assert iterations(run_dir) == [0, 1, 2]
    stored = assert_nothing_lost_or_doubled(run_dir, ["car-0", "car-1"])
    sent_again = resends(logs["a0"]) + resends(logs["a1"])
    assert sent_again >= 1, logs["a0"][-2000:]
    print(f"router down {back - killed:.1f} s; states sent again: {sent_again}; {stored} segments stored once each")


def test_the_overseer_killed_mid_drive_and_started_again_the_run_completes(tmp_path):
    run = "overseer-kill"
    with Cluster(tmp_path, run) as c:
        c.start("learner", "learner", *learner_args(3, 0.5, 0.2))
        c.start("overseer", "overseer", "--seed", str(SEED))
        c.start("a0", "actor", *actor_args("car-0", 1))
        c.wait_for_log("a0", r"iteration 1: drive for", 180)
        time.sleep(0.5)
        c.kill("overseer", signal.SIGKILL)
        c.wait_for_log("a0", r"sending its state again", 30)
        c.start("overseer-again", "overseer", "--seed", str(SEED))
        c.wait_for_log("a0", r"the overseer answers again", 60)
        assert c.wait("learner", 300) == 0, c.log("learner")[-3000:]
        log = c.log("a0")
    run_dir = c.runs_dir / run
    assert iterations(run_dir) == [0, 1, 2]
    assert_nothing_lost_or_doubled(run_dir, ["car-0"])
    waited = float(re.search(r"the overseer answers again \(episode \d+ step \d+, after ([\d.]+) s\)", log).group(1))
    print(f"overseer outage cost {waited:.1f} s of driving; states sent again: {resends(log)}")


def test_a_barrier_with_no_report_says_so_announces_the_phase_again_and_gives_up_at_last(tmp_path):
    run = "barrier"
    with Cluster(tmp_path, run) as c:
        c.start("learner", "learner", *learner_args(1, 0.2, 1.0, "--phase-timeout", "4", "--phase-attempts", "3"))
        c.start("overseer", "overseer", "--seed", str(SEED))
        c.start("a0", "actor", *actor_args("car-0", 1))
        c.wait_for_log("a0", r"iteration 0: demonstrate for", 180)
        c.services["a0"].proc.send_signal(signal.SIGSTOP)  # alive (its token stays) but silent past the timeout
        c.wait_for_log("learner", r"no report from any actor in 4 s \(actors alive: car-0\); announcing the phase again \(attempt 2 of 3\)", 60)
        c.services["a0"].proc.send_signal(signal.SIGCONT)
        assert c.wait("learner", 240) == 0, c.log("learner")[-3000:]
    assert iterations(c.runs_dir / run) == [0]

    # With nobody to report (a token, but no actor behind it), the learner gives up after its attempts.
    run = "barrier-empty"
    with Cluster(tmp_path / "empty", run, actors=("ghost",)) as c, open_session(c.router.client_options("ghost")) as session:
        token = declare_alive(session, run, "actor", "ghost")
        start = time.monotonic()
        c.start("learner", "learner", *learner_args(1, 0.2, 0.2, "--phase-timeout", "1", "--phase-attempts", "2"))
        assert c.wait("learner", 120) == EXIT_GAVE_UP
        took = time.monotonic() - start
        log = c.log("learner")
        token.undeclare()
    assert log.count("no report from any actor in 1 s (actors alive: ghost)") == 1
    assert "no actor reported in 2 x 1 s (actors alive: ghost); giving up at version -1" in log
    assert took < 60, took
