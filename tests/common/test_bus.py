"""Key space, Zenoh options and sessions, and the bus through a real router on loopback: pub/sub, queries, liveliness."""

import json
import os
import queue
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
import typer
import zenoh
from typer.testing import CliRunner

from common import bus, keys
from common.bus import AliveEvent, BusUnreachable, ZenohOptions, declare_alive, open_session, put_reliable, watch_alive, zenoh_config, zenoh_options
from services.router import DEFAULT_CONFIG, router_command
from zenoh_helpers import RouterThread, free_port, wait_until

REPO = Path(__file__).resolve().parents[2]
RUN = "test-run"


@pytest.fixture(scope="module")
def router():
    with RouterThread() as r:
        yield r


@pytest.fixture
def two_clients(router):
    with open_session(router.client_options()) as a, open_session(router.client_options()) as b:
        yield a, b


# -- keys ----------------------------------------------------------------------------------


def test_keys_follow_the_design_table():
    assert keys.actor_state("r1", "car-0") == "lfi/r1/actor/car-0/state"
    assert keys.overseer_command("r1", "car-0") == "lfi/r1/overseer/car-0/command"
    assert keys.learner_ingest("r1", "car-0") == "lfi/r1/learner/ingest/car-0"
    assert keys.learner_report("r1", "car-0") == "lfi/r1/learner/report/car-0"
    assert keys.parse_learner_key("r1", keys.learner_ingest("r1", "car-0"), "ingest") == "car-0"
    assert keys.parse_learner_key("r1", keys.learner_report("r1", "car-7"), "report") == "car-7"
    assert zenoh.KeyExpr(keys.all_learner_ingest("r1")).includes(keys.learner_ingest("r1", "car-7"))
    assert zenoh.KeyExpr(keys.all_learner_reports("r1")).includes(keys.learner_report("r1", "car-7"))
    assert keys.learner_weights("r1") == "lfi/r1/learner/weights"
    assert keys.metrics("r1", "learner", "main") == "lfi/r1/learner/main/metrics"
    assert keys.alive("r1", "actor", "car-0") == "lfi/r1/alive/actor/car-0"


def test_wildcards_match_their_family_and_nothing_else():
    states = zenoh.KeyExpr(keys.all_actor_states("r1"))
    assert states.includes(keys.actor_state("r1", "car-7"))
    assert not states.intersects(keys.actor_state("r2", "car-7"))
    assert not states.intersects(keys.overseer_command("r1", "car-7"))
    alive = zenoh.KeyExpr(keys.all_alive("r1"))
    assert alive.includes(keys.alive("r1", "monitor", "m"))
    assert not alive.intersects(keys.metrics("r1", "actor", "car-0"))
    metrics = zenoh.KeyExpr(keys.all_metrics("r1"))
    assert metrics.includes(keys.metrics("r1", "actor", "car-0"))
    assert metrics.includes(keys.metrics("r1", "learner", "main"))
    assert not metrics.intersects(keys.actor_state("r1", "car-0"))


@pytest.mark.parametrize("name", ["", ".", "..", "a/b", "a*", "**", "$x", "a?b", "a#b", "a b", "tab\t", "nl\n", "@verbatim", "x" * 129, 7, None])
def test_unsafe_names_are_refused(name):
    with pytest.raises(keys.KeyNameError):
        keys.validate_name(name)
    with pytest.raises(keys.KeyNameError):
        keys.actor_state("r1", name)
    with pytest.raises(keys.KeyNameError):
        keys.learner_ingest(name, "car-0")
    with pytest.raises(keys.KeyNameError):
        keys.learner_ingest("r1", name)


@pytest.mark.parametrize("name", ["car-0", "x" * 128, "racetrack-lbb_s0.2024-01-01T12:00", "e@mail", "über", "...", ".hidden", "a..b"])
def test_safe_names_are_kept(name):
    assert keys.validate_name(name) == name
    zenoh.KeyExpr(keys.actor_state(name, name))  # Zenoh agrees the key is canonical


def test_parse_alive_and_actor_state():
    assert keys.parse_alive("r1", keys.alive("r1", "actor", "car-3")) == ("actor", "car-3")
    assert keys.parse_actor_state("r1", keys.actor_state("r1", "car-3")) == "car-3"
    for bad in ["lfi/r2/alive/actor/car-3", "lfi/r1/alive/actor", "lfi/r1/alive/a/b/c"]:
        with pytest.raises(keys.KeyNameError):
            keys.parse_alive("r1", bad)
    with pytest.raises(keys.KeyNameError):
        keys.parse_actor_state("r1", "lfi/r1/actor/a/b/state")


# -- options and config --------------------------------------------------------------------


def test_default_options_are_a_loopback_client_without_multicast():
    conf = zenoh_config(ZenohOptions())
    assert conf.get_json("mode") == json.dumps("client")
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_options_override_the_config_file(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('// a comment\n{ mode: "peer", connect: { endpoints: ["tcp/10.0.0.9:7447"] }, listen: { endpoints: ["tcp/127.0.0.1:0"] } }\n')
    # Nothing on the command line: the file's values stand.
    conf = zenoh_config(zenoh_options(zenoh_config=str(path)))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.0.0.9:7447"]
    # What is given wins over the file.
    conf = zenoh_config(zenoh_options(connect=["tcp/127.0.0.1:9"], mode="client", zenoh_config=str(path)))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    conf = zenoh_config(ZenohOptions(link_lease_ms=2500, gossip=False))
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 2500
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False


def test_bad_options_are_refused(tmp_path):
    with pytest.raises(ValueError):
        ZenohOptions(mode="server")
    with pytest.raises(ValueError):
        ZenohOptions(link_lease_ms=0)
    with pytest.raises(FileNotFoundError):
        zenoh_config(ZenohOptions(config_file=str(tmp_path / "missing.json5")))


def test_cli_values_without_a_file_take_the_defaults():
    assert zenoh_options() == ZenohOptions()
    assert zenoh_options(listen=["tcp/127.0.0.1:7000"], mode="peer").listen == ["tcp/127.0.0.1:7000"]


def test_shared_typer_flags_build_the_options(tmp_path):
    app = typer.Typer()
    got = []

    @app.command()
    def command(connect: bus.ConnectOption = None, listen: bus.ListenOption = None, mode: bus.ModeOption = None, zenoh_config: bus.ZenohConfigOption = None):
        got.append(zenoh_options(connect, listen, mode, zenoh_config))

    runner = CliRunner()
    assert runner.invoke(app, []).exit_code == 0
    result = runner.invoke(app, ["--connect", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2", "--zenoh-mode", "peer", "--listen", "tcp/127.0.0.1:3"])
    assert result.exit_code == 0, result.output
    assert runner.invoke(app, ["--zenoh-config", str(tmp_path / "z.json5")]).exit_code == 0
    assert got == [
        ZenohOptions(),
        ZenohOptions(mode="peer", connect=["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"], listen=["tcp/127.0.0.1:3"]),
        ZenohOptions(mode=None, connect=[], listen=[], config_file=str(tmp_path / "z.json5")),
    ]


def test_deployed_router_config_is_a_quiet_loopback_router():
    conf = zenoh.Config.from_file(DEFAULT_CONFIG)
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False


def test_router_command_help_lists_its_options():
    app = typer.Typer()
    app.command()(router_command)
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "--listen" in result.output and "--zenoh-config" in result.output


def test_a_client_with_no_router_fails_to_open():
    with (
        pytest.raises(BusUnreachable, match="cannot reach a Zenoh router at tcp/127.0.0.1"),
        open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{free_port()}"], gossip=False)),
    ):
        pass


# -- through a router ----------------------------------------------------------------------


def test_session_is_closed_when_the_block_raises(router):
    with pytest.raises(RuntimeError), open_session(router.client_options()) as session:
        raise RuntimeError("boom")
    assert session.is_closed()


def test_pub_sub_round_trip_through_the_router(two_clients):
    a, b = two_clients
    key = keys.metrics(RUN, "actor", "car-0")
    sub = b.declare_subscriber(keys.all_metrics(RUN), zenoh.handlers.FifoChannel(1024))
    pub_key = zenoh.KeyExpr(key)
    # The subscription reaches a's routing table through the router asynchronously.
    assert wait_until(lambda: (put_reliable(a, key, b"probe"), sub.try_recv())[1] is not None, timeout=5)
    got = []

    def receive():
        # Probes still in flight may arrive after the first one; they are 5 bytes long.
        got.extend(s for s in iter(sub.try_recv, None) if len(s.payload) == 64)
        return len(got) >= 500

    for i in range(500):
        put_reliable(a, key, i.to_bytes(4, "little") + bytes(60))
    assert wait_until(receive, timeout=5)
    assert [int.from_bytes(s.payload.to_bytes()[:4], "little") for s in got] == list(range(500))
    assert all(s.key_expr == pub_key for s in got)
    sub.undeclare()


def test_a_mailbox_wakes_its_loop_when_a_query_lands_and_holds_the_query_for_a_later_reply(two_clients):
    a, b = two_clients
    key = keys.learner_weights(RUN)
    wake = threading.Event()
    box = bus.Mailbox(wake, 4)
    queryable = b.declare_queryable(key, box.handler, complete=True)
    try:
        assert bus.wait(wake, 0.2) is False and box.try_recv() is None  # nothing came: it slept its timeout
        assert wait_until(lambda: a.declare_querier(key).matching_status.matching, timeout=5)
        replies: list[bytes] = []
        asker = threading.Thread(target=lambda: replies.extend(r.ok.payload.to_bytes() for r in a.get(key, payload=b"q", timeout=10)))
        asker.start()
        assert bus.wait(wake, 30) is True  # woken by the query, not by the timeout
        query = box.try_recv()
        assert query is not None and box.try_recv() is None and not wake.is_set()
        with query:  # answered after the callback returned: the mailbox kept it open
            query.reply(key, b"answer:" + query.payload.to_bytes())
        asker.join(10)
        assert replies == [b"answer:q"]
    finally:
        queryable.undeclare()


def test_query_round_trip_through_the_router(two_clients):
    a, b = two_clients
    key = keys.learner_weights(RUN)
    queryable = b.declare_queryable(key, zenoh.handlers.FifoChannel(16))
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            query = queryable.try_recv()
            if query is None:
                stop.wait(0.002)
                continue
            with query:
                query.reply(key, b"echo:" + query.payload.to_bytes())

    server = threading.Thread(target=serve)
    server.start()
    try:
        assert wait_until(lambda: a.declare_querier(key).matching_status.matching, timeout=5)
        for i in range(20):
            replies = list(a.get(key, payload=f"q{i}".encode(), timeout=5))
            assert [r.ok.payload.to_bytes() for r in replies] == [f"echo:q{i}".encode()]
    finally:
        stop.set()
        server.join()
        queryable.undeclare()


def test_watch_alive_sees_present_new_and_gone_tokens(two_clients):
    a, b = two_clients
    early = declare_alive(b, RUN, "learner", "main")
    with watch_alive(a, RUN) as watch:
        events: list[AliveEvent] = []
        assert wait_until(lambda: (events.extend(watch.poll()), events)[1], timeout=5)
        assert events[0] == AliveEvent("learner", "main", True, keys.alive(RUN, "learner", "main"))
        late = declare_alive(b, RUN, "actor", "car-1")
        assert wait_until(lambda: (events.extend(watch.poll()), len(events) >= 2)[1], timeout=5)
        assert (events[1].role, events[1].ident, events[1].alive) == ("actor", "car-1", True)
        late.undeclare()
        assert wait_until(lambda: (events.extend(watch.poll()), len(events) >= 3)[1], timeout=5)
        assert (events[2].ident, events[2].alive) == ("car-1", False)
    early.undeclare()


def test_watch_alive_into_a_queue_ignores_other_runs(two_clients):
    a, b = two_clients
    q: queue.Queue = queue.Queue()
    with watch_alive(a, RUN, q) as watch:
        other = declare_alive(b, "other-run", "actor", "car-9")
        mine = declare_alive(b, RUN, "monitor", "m0")
        event = q.get(timeout=5)
        assert (event.role, event.ident, event.alive) == ("monitor", "m0", True)
        with pytest.raises(RuntimeError):
            watch.poll()
        mine.undeclare()
        assert q.get(timeout=5).alive is False
        other.undeclare()
    assert q.empty()


def test_liveliness_delete_after_sigkill(router):
    holder = textwrap.dedent(
        f"""
        import time
        from common.bus import ZenohOptions, declare_alive, open_session
        with open_session(ZenohOptions(connect=[{router.endpoint!r}], gossip=False)) as s:
            declare_alive(s, {RUN!r}, "actor", "victim")
            print("ready", flush=True)
            time.sleep(60)
        """
    )
    with open_session(router.client_options()) as session, watch_alive(session, RUN) as watch:
        proc = subprocess.Popen([sys.executable, "-c", holder], cwd=REPO, stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            events: list[AliveEvent] = []
            assert wait_until(lambda: (events.extend(watch.poll()), any(e.ident == "victim" and e.alive for e in events))[1], timeout=5)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
            # The socket closes with the process: the router withdraws the token at once.
            assert wait_until(lambda: (events.extend(watch.poll()), any(e.ident == "victim" and not e.alive for e in events))[1], timeout=5)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_router_process_stops_cleanly_on_sigterm():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    script = f"import logging; logging.basicConfig(level=logging.INFO); from services.router import run_router; run_router([{endpoint!r}], secrets=None)"
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        lines = []
        for line in proc.stderr:
            lines.append(line)
            if "listening on" in line:
                break
        assert endpoint in "".join(lines)
        with open_session(ZenohOptions(connect=[endpoint], gossip=False)) as session:
            assert session.info.routers_zid()
        proc.send_signal(signal.SIGTERM)
        rest = proc.communicate(timeout=10)[1]
        assert proc.returncode == 0, rest
        assert "router closed" in rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_run_router_in_a_thread_stops_on_its_event():
    with RouterThread() as r, open_session(r.client_options()) as session:
        assert session.info.routers_zid()
    assert not r._thread.is_alive()
