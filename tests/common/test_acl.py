"""A secured router of one run (services/router.py with the secrets of services/lab/launcher/credentials.py): each role
does its job and no other's; credentials are kept owner-only; links off the host are TLS, checked against
the run's CA. Real sessions on loopback; the whole attack on a real run is tests/test_outsider.py."""

import json
import threading

import pytest
import zenoh

from common import keys
from common.bus import BusUnreachable, ZenohOptions, open_session, put_reliable
from common.credentials import Credentials, CredentialsError, Secrets
from common.signing import ensure_key_pair
from services.lab.launcher.credentials import make_secrets, write_bundle
from services.router import secure_config
from zenoh_helpers import RouterThread, free_port, wait_until

RUN = "r1"


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    secrets = make_secrets(RUN, tmp_path_factory.mktemp("run") / "secrets", ["car-0", "car-1"])
    with RouterThread(secrets=secrets.root) as router:
        yield router


def collect(session: zenoh.Session, key: str) -> list[str]:
    got: list[str] = []
    session.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes().decode()))
    return got


def test_each_role_is_heard_on_its_own_keys_and_nowhere_else(secured):
    o = secured.client_options
    with (
        open_session(o("car-0")) as car,
        open_session(o("overseer")) as overseer,
        open_session(o("learner")) as learner,
        open_session(o("monitor")) as mon,
        open_session(o("monitor")) as witness,
    ):
        to_car, to_overseer, seen = (
            collect(car, keys.overseer_command(RUN, "car-0")),
            collect(overseer, keys.all_actor_states(RUN)),
            collect(witness, f"lfi/{RUN}/**"),
        )
        weights = collect(car, keys.learner_weights(RUN))
        threading.Event().wait(0.3)  # the subscriptions reach the router
        for session, key, text in [
            (car, keys.actor_state(RUN, "car-0"), "state"),
            (car, keys.actor_state(RUN, "car-1"), "forged state"),
            (overseer, keys.overseer_command(RUN, "car-0"), "verdict"),
            (mon, keys.overseer_command(RUN, "car-0"), "forged verdict"),
            (learner, keys.learner_weights(RUN), "weights"),
            (overseer, keys.learner_weights(RUN), "forged weights"),
        ]:
            put_reliable(session, key, text.encode())
        assert wait_until(lambda: len(seen) >= 3, timeout=5)
        assert wait_until(lambda: "verdict" in to_car and "weights" in weights, timeout=5)
        threading.Event().wait(0.3)
        # a session hears its own puts locally; what crossed the router is what the others got
        assert to_overseer == ["state"] and sorted(seen) == ["state", "verdict", "weights"]
        assert "forged verdict" not in to_car and "forged weights" not in weights


def test_only_the_learner_serves_ingest_and_an_actor_queries_only_its_own_key(secured):
    o = secured.client_options
    taken = []
    with open_session(o("learner")) as learner, open_session(o("car-0")) as car, open_session(o("car-1")) as thief, open_session(o("car-1")) as asker:
        learner.declare_queryable(keys.all_learner_ingest(RUN), lambda q: q.reply(q.key_expr, b"ack"))
        thief.declare_queryable(keys.learner_ingest(RUN, "car-0"), lambda q: (taken.append(1), q.reply(q.key_expr, b"forged ack")))
        querier = car.declare_querier(keys.learner_ingest(RUN, "car-0"), timeout=2)
        assert wait_until(lambda: querier.matching_status.matching, timeout=5)  # told of the learner's queryable
        answers = [r.ok.payload.to_bytes() for r in querier.get(payload=b"segment") if r.ok is not None]
        stolen = [r for r in asker.get(keys.learner_ingest(RUN, "car-0"), payload=b"segment", timeout=1) if r.ok is not None]
    assert answers == [b"ack"] and taken == [] and stolen == []


def test_a_forged_liveliness_token_is_seen_by_no_one(secured):
    o = secured.client_options
    with open_session(o("learner")) as learner, open_session(o("car-0")) as car:
        events: list[str] = []
        learner.liveliness().declare_subscriber(f"lfi/{RUN}/alive/**", lambda s: events.append(str(s.key_expr)), history=True)
        held = [car.liveliness().declare_token(keys.alive(RUN, role, ident)) for role, ident in (("actor", "car-0"), ("actor", "car-9"), ("learner", "main"))]
        assert wait_until(lambda: events, timeout=5)
        threading.Event().wait(0.5)
        del held
    assert set(events) == {keys.alive(RUN, "actor", "car-0")}


def test_no_credentials_a_wrong_password_or_a_readable_file_get_no_session(secured, tmp_path):
    with pytest.raises(BusUnreachable, match="without credentials"):
        open_session(secured.client_options()).__enter__()
    real = Credentials.load(Secrets(secured.secrets).credentials_file("car-0"))
    wrong = tmp_path / "wrong.json"
    Credentials(real.run, real.user, real.role, "guessed", real.ca).dump(wrong)
    with pytest.raises(BusUnreachable, match="with this --credentials file"):
        open_session(secured.client_options(credentials=str(wrong))).__enter__()
    wrong.chmod(0o644)
    with pytest.raises(CredentialsError, match=r"may be read by others \(mode 0644\)"):
        open_session(secured.client_options(credentials=str(wrong))).__enter__()


def test_the_secrets_are_owner_only_and_a_bundle_holds_no_more_than_its_host_needs(tmp_path):
    s = make_secrets(RUN, tmp_path / "secrets", ["car-0"])
    modes = {p.relative_to(s.root).as_posix(): p.stat().st_mode & 0o777 for p in [s.root, *s.root.rglob("*")]}
    assert all(mode == (0o700 if (s.root / name).is_dir() else 0o600) for name, mode in modes.items()), modes
    again = make_secrets(RUN, s.root, ["car-0", "truck-1"])  # completes, keeps what exists
    assert Credentials.load(again.credentials_file("car-0")) == Credentials.load(s.credentials_file("car-0"))
    assert set(again.users()) == {"learner", "overseer", "monitor", "estop", "router", "car-0", "truck-1"}
    assert "truck-1:" in again.dictionary.read_text()
    with pytest.raises(CredentialsError, match="no weights public key"):
        write_bundle(again, "host-b", ["truck-1"], tmp_path / "run" / "signing" / "weights.pub")
    _, public = ensure_key_pair(tmp_path / "run")
    bundle = Secrets(write_bundle(again, "host-b", ["truck-1"], public))
    assert set(bundle.users()) == {"router", "monitor", "truck-1"} and not bundle.ca_key.exists() and not bundle.router_key.exists()
    assert bundle.weights_key.read_bytes() == public.read_bytes() and not list(bundle.root.rglob("weights.key"))
    assert [line.split(":")[0] for line in bundle.dictionary.read_text().splitlines()] == ["monitor", "router", "truck-1"]
    with pytest.raises(CredentialsError, match="run 'r1', not 'r2'"):
        make_secrets("r2", s.root)
    with pytest.raises(ValueError, match="role's name"):
        make_secrets(RUN, s.root, ["learner"])


def test_a_secured_router_refuses_plain_links_off_the_host(tmp_path):
    s = make_secrets(RUN, tmp_path / "secrets")
    for endpoints, ok in [(["tcp/127.0.0.1:7447", "tls/0.0.0.0:7448"], True), (["tcp/0.0.0.0:7447"], False), (["udp/10.0.0.2:7447"], False)]:
        conf = zenoh.Config()
        conf.insert_json5("listen/endpoints", json.dumps(endpoints))
        if ok:
            secure_config(conf, s)
            assert json.loads(conf.get_json("transport/link/tls/listen_certificate")) == str(s.router_cert.resolve())
        else:
            with pytest.raises(CredentialsError, match="in clear off this host"):
                secure_config(conf, s)


def test_tls_links_are_checked_against_the_runs_ca(tmp_path):
    s = make_secrets(RUN, tmp_path / "secrets")
    other = make_secrets("other", tmp_path / "other")
    tls = f"tls/127.0.0.1:{free_port()}"
    with RouterThread(secrets=s.root, listen=[tls]) as router:
        with open_session(ZenohOptions(connect=[tls], gossip=False, credentials=str(s.credentials_file("monitor")))) as session:
            assert session.info.routers_zid()
        # the same user and password, but another run's CA: the router's certificate is not trusted
        mine = Credentials.load(s.credentials_file("monitor"))
        foreign = tmp_path / "foreign.json"
        Credentials(mine.run, mine.user, mine.role, mine.password, Credentials.load(other.credentials_file("monitor")).ca).dump(foreign)
        with pytest.raises(BusUnreachable):
            open_session(ZenohOptions(connect=[tls], gossip=False, credentials=str(foreign))).__enter__()
        assert router.endpoint.startswith("tcp/127.0.0.1:")


def test_the_estop_asks_an_actor_only_that_actor_answers_and_no_actor_stops_another(secured):
    o = secured.client_options
    stopped: list[bytes] = []
    taken: list[int] = []
    key = keys.actor_estop(RUN, "car-0")
    with (
        open_session(o("car-0")) as car,
        open_session(o("car-1")) as thief,
        open_session(o("car-1")) as asker,
        open_session(o("estop")) as estop,
        open_session(o("monitor")) as mon,
    ):
        car.declare_queryable(key, lambda q: (stopped.append(q.payload.to_bytes()), q.reply(q.key_expr, b"ack")))
        car.declare_subscriber(key, lambda s: stopped.append(s.payload.to_bytes()))
        thief.declare_queryable(key, lambda q: (taken.append(1), q.reply(q.key_expr, b"forged ack")))
        querier = estop.declare_querier(key, timeout=2)
        assert wait_until(lambda: querier.matching_status.matching, timeout=5)  # told of the actor's queryable
        answers = [r.ok.payload.to_bytes() for r in querier.get(payload=b"stop") if r.ok is not None]
        # (another session of car-1: a session's own queryable answers its queries locally, as it hears its own puts)
        forged = [r for s, p in ((asker, b"thief"), (mon, b"monitor")) for r in s.get(key, payload=p, timeout=1) if r.ok is not None]
        for session, text in ((asker, b"thief put"), (mon, b"monitor put"), (estop, b"put")):
            put_reliable(session, key, text)
        assert wait_until(lambda: b"put" in stopped, timeout=5)
        threading.Event().wait(0.3)
    # the e-stop's query reached car-0 alone, and only its acknowledgement came back; no one else's query or put got through
    assert answers == [b"ack"] and taken == [] and forged == [] and sorted(stopped) == [b"put", b"stop"]


def test_an_actor_follows_the_overseers_tokens_only_and_the_estop_the_actors(secured):
    o = secured.client_options
    with (
        open_session(o("car-0")) as car,
        open_session(o("overseer")) as overseer,
        open_session(o("learner")) as learner,
        open_session(o("estop")) as estop,
    ):
        held = [overseer.liveliness().declare_token(keys.alive(RUN, "overseer", "sim")), learner.liveliness().declare_token(keys.alive(RUN, "learner", "main"))]
        held.append(car.liveliness().declare_token(keys.alive(RUN, "actor", "car-0")))
        overseers: list[str] = []
        everything: list[str] = []
        car.liveliness().declare_subscriber(keys.all_alive(RUN, "overseer"), lambda s: overseers.append(str(s.key_expr)), history=True)
        car.liveliness().declare_subscriber(keys.all_alive(RUN), lambda s: everything.append(str(s.key_expr)), history=True)
        assert wait_until(lambda: overseers, timeout=5)
        present = [str(r.ok.key_expr) for r in estop.liveliness().get(keys.alive(RUN, "actor", "car-0"), timeout=2) if r.ok is not None]
        learner_seen = [r for r in estop.liveliness().get(keys.alive(RUN, "learner", "main"), timeout=1) if r.ok is not None]
        threading.Event().wait(0.3)
        del held
    # the learner's token reaches none of the actor's subscribers: the router refuses it the whole alive/** (what that
    # subscriber gets is its own session's token and the overseer's, which the session hands every matching subscriber)
    assert set(overseers) == {keys.alive(RUN, "overseer", "sim")}
    assert set(everything) == {keys.alive(RUN, "overseer", "sim"), keys.alive(RUN, "actor", "car-0")}
    assert present == [keys.alive(RUN, "actor", "car-0")] and learner_seen == []


def test_verdicts_put_again_and_the_schedule_asked_again_reach_only_their_own(secured):
    from common.bus import put_latest, put_safety

    o = secured.client_options
    with (
        open_session(o("car-0")) as car,
        open_session(o("car-1")) as other,
        open_session(o("overseer")) as overseer,
        open_session(o("learner")) as learner,
        open_session(o("monitor")) as mon,
    ):
        verdicts, overheard = collect(car, keys.overseer_command(RUN, "car-0")), collect(other, keys.overseer_command(RUN, "car-0"))
        metrics = collect(mon, keys.metrics(RUN, "overseer", "sim"))
        learner.declare_queryable(keys.learner_schedule(RUN), lambda q: q.reply(q.key_expr, b"schedule"))
        other.declare_queryable(keys.learner_schedule(RUN), lambda q: q.reply(q.key_expr, b"forged schedule"))
        # The subscribers' declarations reach the router in their own time (later on a loaded machine): put until
        # the first one arrives, then count from there.
        verdict_key = keys.overseer_command(RUN, "car-0")
        assert wait_until(lambda: put_safety(overseer, verdict_key, b"ready") or verdicts, timeout=10, interval=0.05)
        assert wait_until(lambda: put_latest(overseer, keys.metrics(RUN, "overseer", "sim"), b"ready") or metrics, timeout=10, interval=0.05)
        threading.Event().wait(0.3)
        verdicts.clear()
        metrics.clear()
        for _ in range(3):  # the overseer's heartbeat: the newest verdict again
            put_safety(overseer, keys.overseer_command(RUN, "car-0"), b"verdict")
        put_safety(mon, keys.overseer_command(RUN, "car-0"), b"forged verdict")
        put_latest(overseer, keys.metrics(RUN, "overseer", "sim"), b"metrics")
        assert wait_until(lambda: len(verdicts) >= 3 and metrics, timeout=5)
        asked = [r.ok.payload.to_bytes() for _ in range(2) for r in car.get(keys.learner_schedule(RUN), timeout=1) if r.ok is not None]
        threading.Event().wait(0.3)
    assert verdicts == [b"verdict".decode()] * 3 and overheard == [] and metrics == ["metrics"]
    assert asked == [b"schedule", b"schedule"]
