"""An outsider against a default (secured) `deploy/up.sh` run: nothing forged is executed, stored or taken over.

The attacker is tests/outsider.py, a plain zenoh + msgpack + numpy client. It tries
without credentials and with a made-up user, then with stolen credentials of an actor
(car-0), the monitor and the e-stop role: verdicts for both cars, another car's states,
e-stops, the schedule, weights at version 2^62, the learner's metrics, segments and
reports for and as the other car, a second queryable on the learner's ingest and report
keys, and liveliness tokens that would hold the sync barrier. Each is counted, and so is
what a witness with the monitor's rights saw delivered; the run must then end as it would
have, with nothing forged in its data set or its metrics. The control: the same attack on
an `--insecure` run, with no credentials at all, gets every kind through the bus (the
forged weights too, which the actors then refuse: the signature is not the bus's).
"""

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from torch import nn

import outsider
from common import signing
from common.codec import (
    ScheduleMessage,
    decode_estop,
    decode_report,
    decode_schedule,
    decode_segment,
    decode_verdict,
    decode_weights,
    encode_schedule,
    encode_verdict,
    encode_weights,
)
from common.credentials import Secrets
from common.driving import Verdict
from common.model_settings import ModelSettings
from common.signing import SignatureError, WeightsSigner, WeightsVerifier
from common.weights import to_named_tensors
from services.learner.admission import DatasetSpec, check_sender
from services.learner.dataset import SegmentStore
from services.learner.settings import IngestSettings
from zenoh_helpers import free_port

ROOT = Path(__file__).parent.parent
BUDGET = ["--actors", "2", "--scenario", "racetrack", "--iterations", "1", "--minutes-per-iteration", "0.2", "--bc-minutes", "0.2", "--bc-steps", "4"]
BUDGET += ["--train-steps", "3"]


def test_the_outsiders_forgeries_are_valid_messages():
    """Were the bus open, each forgery would be accepted by its receiver: the attack is a real one."""
    segment = decode_segment(outsider.forged_segment("car-0", "car-1"))
    assert segment.actor_id == "car-1" and np.allclose(segment.label[:, 0], outsider.FORGED_STEER)
    DatasetSpec.of(ModelSettings(), IngestSettings()).check(segment)  # the shape of a default run's data set
    check_sender(segment, "car-1")  # and, on its own key, its sender's
    assert decode_report(outsider.forged_report("car-1", 0, "drive")).metrics["distance_without_intervention"] == 199_998.0
    assert decode_estop(outsider.forged_estop("car-1")).actor_id == "car-1"
    real_schedule = encode_schedule(ScheduleMessage(0, "drive", 0, 1.0, "lbb", 3, 5, 5, 100))
    assert decode_schedule(outsider.altered(real_schedule, phase="done", iteration=outsider.FORGED_EPISODE)).phase == "done"
    real = encode_verdict("car-1", Verdict(episode=3, step=40, takeover=False, danger=False, action=None))
    _, verdict = decode_verdict(outsider.altered(real, takeover=True, action=[outsider.FORGED_STEER, 0.0]))
    assert verdict.takeover and np.isclose(verdict.action[0], outsider.FORGED_STEER)


def test_the_outsiders_weights_are_valid_but_for_the_signature_it_cannot_remake(tmp_path):
    """Forged weights are a valid message in the real frame: only the learner's signature gives them away."""
    signer = WeightsSigner.for_run(tmp_path, "out")
    real = signer.sign(encode_weights(to_named_tensors(nn.Linear(2, 2), 3), "subgoal", "fp"))
    forged = outsider.altered_weights(real, version=outsider.FORGED_VERSION)
    assert decode_weights(forged[signing.HEADER_BYTES :]).version == outsider.FORGED_VERSION
    verifier = WeightsVerifier.from_file(signing.public_key_path(tmp_path), "out")
    assert decode_weights(bytes(verifier.verify(real))).version == 3
    with pytest.raises(SignatureError, match="forged or altered"):
        verifier.verify(forged)


def start_up(tmp_path: Path, port: int, *extra: str) -> tuple[subprocess.Popen, list[str], threading.Event]:
    env = {k: v for k, v in os.environ.items() if k != "SDL_VIDEODRIVER"}
    args = ["bash", str(ROOT / "deploy" / "up.sh"), "--runs-dir", str(tmp_path), "--port", str(port), "--run", "out", *BUDGET, *extra]
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, start_new_session=True)
    lines: list[str] = []
    on_bus = threading.Event()

    def read() -> None:
        for line in p.stdout:
            lines.append(line)
            if "services on the bus" in line:
                on_bus.set()
        on_bus.set()

    threading.Thread(target=read, daemon=True).start()
    return p, lines, on_bus


def attack(tmp_path: Path, spec: dict) -> dict:
    """Run tests/outsider.py (a process of its own, no lfi code) with ``spec``; its counts."""
    (tmp_path / "spec.json").write_text(json.dumps({"run": "out", "seconds": 40, "victim": "car-1", **spec}))
    done = subprocess.run([sys.executable, str(ROOT / "tests" / "outsider.py"), str(tmp_path / "spec.json")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    counts = json.loads(done.stdout)
    print("outsider counts:", json.dumps(counts))
    return counts


def test_on_an_insecure_bus_the_same_attack_gets_through(tmp_path):
    """The control: `--insecure`, the attacker needs no credentials at all, and every kind of forgery is delivered."""
    port = free_port()
    p, lines, on_bus = start_up(tmp_path, port, "--insecure")
    try:
        assert on_bus.wait(180) and p.poll() is None, "".join(lines)[-3000:]
        counts = attack(tmp_path, {"endpoint": f"tcp/127.0.0.1:{port}", "anonymous": True, "me": "car-0"})
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # the run is wrecked: forged e-stops ended its actors
    assert counts["opened_without_credentials"] == 1
    # everything forged got through (weights only if the run lived to publish some before the forged e-stops)
    forged, delivered = counts["forged"], counts["delivered"]
    assert all(forged[k] > 0 for k in ("verdict", "state", "estop", "schedule", "metrics")), forged
    assert delivered == forged
    assert counts["replies"]["ingest"] > 0 and counts["replies"]["report"] > 0 and counts["replies"]["estop"] > 0
    assert {"lfi/out/alive/actor/car-9", "lfi/out/alive/learner/forged"} <= set(counts["forged_tokens_seen"])


def test_an_outsider_steers_nothing_in_a_secured_run(tmp_path):
    port = free_port()
    p, lines, on_bus = start_up(tmp_path, port)
    try:
        assert on_bus.wait(180) and p.poll() is None, "".join(lines)[-3000:]
        users = Secrets(tmp_path / "out" / "secrets")
        thieves = [str(users.credentials_file(u)) for u in ("car-0", "monitor", "estop")]
        counts = attack(tmp_path, {"endpoint": f"tcp/127.0.0.1:{port}", "witness": str(users.credentials_file("monitor")), "thieves": thieves})
        assert p.wait(240) == 0, "".join(lines)[-3000:]
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert counts["opened_without_credentials"] == 0 and counts["opened_with_made_up_user"] == 0
    forged = counts["forged"]
    assert forged["weights"] == 3 and all(n >= 10 for n in forged.values() if n != forged["weights"]), forged
    assert counts["delivered"] == dict.fromkeys(forged, 0)
    assert counts["replies"] == {"ingest": 0, "report": 0, "estop": 0} and counts["queries_taken"] == 0
    assert counts["forged_tokens_seen"] == []
    # the witness works: it saw the real run (its verdicts, states, schedule) and every real token
    assert counts["witness_saw"]["samples"] > 100
    assert {f"lfi/out/alive/actor/car-{i}" for i in range(2)} | {"lfi/out/alive/learner/main"} <= set(counts["witness_saw"]["tokens"])
    run = tmp_path / "out"
    metrics = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["iteration"] for m in metrics] == [0] and all(m["actors"] == 2 for m in metrics)
    assert all(m["distance_without_intervention"] < 1000 for m in metrics)  # no forged report's 199,998 m
    with SegmentStore(run / "dataset") as store:
        segments = list(store.segments())
    assert segments and {s.actor_id for s in segments} == {"car-0", "car-1"}
    assert not any(s.episode == outsider.FORGED_EPISODE for s in segments)
    assert not any(np.any(np.isclose(s.label[s.labelled, 0], outsider.FORGED_STEER, atol=1e-6)) for s in segments)
    logs = {name: (run / "logs" / f"{name}.log").read_text() for name in ("learner", "actor-0", "actor-1")}
    assert "car-9" not in logs["learner"] and str(outsider.FORGED_VERSION) not in logs["actor-0"] + logs["actor-1"]
    assert "e-stop" not in (logs["actor-0"] + logs["actor-1"]).lower()
