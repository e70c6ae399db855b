"""The actor-learner system as separate processes over a real Zenoh router on loopback."""

import json
import math
import signal

import pytest

from cluster_helpers import Cluster
from common import keys, latency
from common.bank import TestBank
from common.bus import open_session
from common.codec import decode_metrics, decode_state
from common.world import WorldSettings
from factories import log_records
from services.lab.experiments.experiment import run_experiment
from services.learner.dataset import SegmentStore
from services.learner.settings import ExperimentSettings, LearnerSettings

TIMING = {"drive_s", "train_s", "samples_per_s", "actors", "policy_lag"}
SEED = 5


def learner_args(iterations, minutes=0.25, bc_minutes=0.25, *extra):
    return [
        "--scenario",
        "racetrack",
        "--policy",
        "subgoal",
        "--collect",
        "lbb",
        "--k",
        "3",
        "--seed",
        str(SEED),
        "--iterations",
        str(iterations),
        "--minutes-per-iteration",
        str(minutes),
        "--bc-minutes",
        str(bc_minutes),
        "--bc-steps",
        "4",
        "--train-steps",
        "3",
        "--batch-size",
        "8",
        "--threads",
        "1",
        *extra,
    ]


def actor_args(actor_id, seed=SEED):
    return ["--id", actor_id, "--seed", str(seed), "--scenario", "racetrack", "--policy", "subgoal"]


def segments(run_dir):
    with SegmentStore(run_dir / "dataset") as store:
        return {seg.segment_id: seg for seg in store.segments()}


def metrics_lines(run_dir):
    return [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


def stable(lines):
    return [{k: v for k, v in line.items() if k not in TIMING} for line in lines]


def test_one_actor_on_the_bus_builds_the_same_data_set_as_one_process(tmp_path):
    solo = ExperimentSettings(
        run="solo",
        runs_dir=str(tmp_path / "solo"),
        policy="subgoal",
        collect="lbb",
        k=3,
        iterations=2,
        minutes_per_iteration=0.25,
        bc_minutes=0.25,
        seed=SEED,
        world=WorldSettings(scenario="racetrack"),
        learner=LearnerSettings(bc_steps=4, steps_per_iteration=3, batch_size=8, threads=1),
        bank=TestBank(episodes=0),
    )
    expected_lines = run_experiment(solo)
    expected = segments(tmp_path / "solo" / "solo")

    states = []
    with Cluster(tmp_path, "bus") as c, open_session(c.router.client_options("monitor")) as watcher:
        watcher.declare_subscriber(keys.all_actor_states("bus"), lambda sample: states.append(sample.payload.to_bytes()))
        c.start("learner", "learner", *learner_args(2))
        c.start("overseer", "overseer", "--seed", str(SEED))
        c.start("actor", "actor", *actor_args("car-0"))
        assert c.wait("learner", 180) == 0, c.log("learner")[-3000:]
        assert c.wait("actor", 30) == 0
    run_dir = c.runs_dir / "bus"
    # the live sub-goal distance travels with the states of the drive phases, finite
    decoded = [decode_state(x) for x in states]
    distances = [m.extra["subgoal_distance"] for m in decoded if "subgoal_distance" in m.extra]
    assert len(distances) > 10 and all(math.isfinite(d) and d >= 0 for d in distances)
    assert not any("subgoal_distance" in m.extra for m in decoded if m.extra.get("demonstrate"))
    got = segments(run_dir)
    assert sorted(got) == sorted(expected) and len(got) >= 4
    for sid, seg in expected.items():
        assert got[sid].equals(seg), sid
    assert stable(metrics_lines(run_dir)) == stable(expected_lines)
    assert all(line["policy_lag"] == {"min": 0, "mean": 0.0, "max": 0} for line in metrics_lines(run_dir))


def test_a_killed_actor_is_dropped_rejoins_with_the_latest_weights_and_nothing_is_lost(tmp_path):
    with Cluster(tmp_path, "kill") as c:
        # 6 iterations of 1 simulated minute: the restarted actor (about 1.5 s to start)
        # must find the run still going however fast this machine drives.
        c.start("learner", "learner", *learner_args(6, 1.0, 0.2, "--min-actors", "2"))
        c.start("overseer", "overseer", "--seed", str(SEED))
        c.start("a0", "actor", *actor_args("car-0", 1))
        c.start("a1", "actor", *actor_args("car-1", 2))
        c.wait_for_log("a1", r"iteration 1: drive for", 120)
        c.kill("a1", signal.SIGKILL)
        c.wait_for_log("learner", r"dropping actor car-1 from iteration 1", 60)
        c.wait_for_log("learner", r"iteration 1: [\d.]+ m without intervention \(1 actors\)", 60)
        c.start("a1-again", "actor", *actor_args("car-1", 2))
        m = c.wait_for_log("a1-again", r"now driving version (\d+)", 60)
        assert c.wait("learner", 180) == 0
    run_dir = c.runs_dir / "kill"
    lines = metrics_lines(run_dir)
    assert [line["iteration"] for line in lines] == [0, 1, 2, 3, 4, 5]
    assert [line["actors"] for line in lines][:2] == [2, 1] and lines[-1]["actors"] == 2
    assert int(m.group(1)) >= 2  # the weights current when it came back, not those it died with
    stored = segments(run_dir)
    assert log_records(run_dir / "dataset") == len(stored)  # nothing stored twice
    for actor in ("car-0", "car-1"):
        assert not any((run_dir / "spool" / actor).glob("*.seg"))  # everything cut was acknowledged
    assert {s.actor_id for s in stored.values()} == {"car-0", "car-1"}


def test_learner_stopped_mid_iteration_resumes_from_disk_and_spooled_segments_arrive(tmp_path):
    with Cluster(tmp_path, "restart") as c:
        c.start("learner", "learner", *learner_args(3, 0.5, 0.2))
        c.start("overseer", "overseer", "--seed", str(SEED))
        c.start("a0", "actor", *actor_args("car-0", 1))
        c.wait_for_log("a0", r"iteration 1: drive for", 120)
        c.kill("learner", signal.SIGKILL)
        spool = c.runs_dir / "restart" / "spool" / "car-0"
        c.wait_for_log("a0", r"waiting for the learner to acknowledge", 60)
        waiting = len(list(spool.glob("*.seg")))
        before = set(segments(c.runs_dir / "restart"))
        c.start("learner-again", "learner", *learner_args(3, 0.5, 0.2), "--resume")
        assert c.wait("learner-again", 180) == 0, c.log("learner-again")[-3000:]
    run_dir = c.runs_dir / "restart"
    stored = segments(run_dir)
    assert waiting > 0 and before < set(stored)
    assert log_records(run_dir / "dataset") == len(stored)
    assert not any(spool.glob("*.seg"))
    assert [line["iteration"] for line in metrics_lines(run_dir)] == [0, 1, 2]


def test_garbage_on_every_key_is_dropped_and_counted_and_the_run_goes_on(tmp_path):
    from common.codec import ScheduleMessage, encode_schedule

    run = "junk"
    with Cluster(tmp_path, run) as c:
        c.start("learner", "learner", *learner_args(3, 1.0, 0.2))  # long enough to still be up for the garbage
        c.start("overseer", "overseer", "--seed", str(SEED))
        c.start("a0", "actor", *actor_args("car-0", 1))
        c.wait_for_log("a0", r"iteration 0: drive for", 120)
        schedule = encode_schedule(ScheduleMessage(0, "drive", 0, 1.0, "lbb", 3, 5, 5, 100))
        # Garbage from senders the access-control list lets send on each key (their users, broken): what the
        # receivers' own checks must catch. (What no user may send is tests/test_outsider.py's.)
        for user, key, payload in [
            ("car-0", keys.actor_state(run, "car-0"), b"\x93garbage"),
            ("car-9", keys.actor_state(run, "car-9"), b""),
            ("overseer", keys.overseer_command(run, "car-0"), b"\xc1"),
            ("learner", keys.learner_weights(run), b"not weights"),
            ("learner", keys.learner_schedule(run), schedule[:-3]),
            ("learner", keys.learner_schedule(run), schedule.replace(b"\xa1v\x01", b"\xa1v\x63", 1)),
        ]:
            with open_session(c.router.client_options(user)) as s:
                s.put(key, payload)
        errors = []
        with open_session(c.router.client_options("car-0")) as s:
            for key, payload in [
                (keys.learner_ingest(run, "car-0"), b"junk"),
                (keys.learner_ingest(run, "car-0"), bytes(65 * 1024 * 1024)),
                (keys.learner_report(run, "car-0"), b"\x80"),
            ]:
                for reply in s.get(key, payload=payload, timeout=10):
                    errors.append(reply.err is not None)
        assert errors == [True, True, True]
        assert c.wait("learner", 180) == 0
        assert c.wait("a0", 30) == 0
        logs = {name: c.log(name) for name in ("learner", "overseer", "a0")}
    assert logs["overseer"].count("dropped a state") == 2
    assert "dropped a verdict" in logs["a0"] and "refused weights" in logs["a0"]
    assert logs["a0"].count("dropped a schedule") == 2
    assert "dropped a report" in logs["learner"]
    assert logs["learner"].count("refused") + logs["learner"].count("rejected") >= 2
    assert [line["iteration"] for line in metrics_lines(c.runs_dir / run)] == [0, 1, 2]


def test_async_schedule_keeps_actors_driving_and_counts_policy_lag(tmp_path):
    events = []

    def on_metrics(sample):
        m = decode_metrics(sample.payload.to_bytes())
        event = latency.parse(m.role, m.id, m.values)
        if event is not None:
            events.append(event)

    with Cluster(tmp_path, "free") as c, open_session(c.router.client_options("monitor")) as watcher:
        watcher.declare_subscriber(keys.all_metrics("free"), on_metrics)
        c.start("learner", "learner", *learner_args(3, 0.2, 0.2, "--schedule", "async", "--publish-every", "3"))
        c.start("overseer", "overseer", "--seed", str(SEED))
        c.start("a0", "actor", *actor_args("car-0", 1))
        assert c.wait("learner", 180) == 0, c.log("learner")[-3000:]
        assert c.wait("a0", 60) == 0
        actor_log = c.log("a0")
    lines = metrics_lines(c.runs_dir / "free")
    assert [line["iteration"] for line in lines] == [0, 1, 2]
    versions = [line["policy_version"] for line in lines]
    assert versions == sorted(versions) and versions[-1] >= 1
    assert all(set(line["policy_lag"]) == {"min", "mean", "max"} and line["policy_lag"]["min"] >= 0 for line in lines)
    assert "demonstrate for" in actor_log and actor_log.count("(drive): drove") >= 3
    assert "now driving version 1" in actor_log  # swapped mid-drive, no barrier
    # the takeover-to-weights latency: versions 0 (behaviour cloning), 1 and 2 (a round after each of the first two lines)
    assert sorted(e.version for e in events if isinstance(e, latency.Published)) == [0, 1, 2]
    takeovers = [e for e in events if isinstance(e, latency.Takeover)]
    joined, pending = latency.join(events, actors={"car-0"})
    assert joined and len(joined) + pending == len(takeovers)
    for t in joined:
        parts = t.parts
        assert t.version in (1, 2) and all(v >= 0 for v in parts.values()), parts
        assert sum(v for name, v in parts.items() if name != "total") == pytest.approx(parts["total"])
