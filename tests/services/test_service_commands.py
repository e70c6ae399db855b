"""The service commands' options come from their settings dataclasses: `--help` shows
each docstring and default, a TOML file sets values, a flag beats the file, a typo in a
choice exits 2 naming the choices before anything is created."""

from __future__ import annotations

import time
import tomllib
from pathlib import Path

import pytest

import services.actor.cli
import services.monitor.cli
import services.router
from cli_helpers import assert_help_documents, capture, invoke
from common import keys
from common.bus import declare_alive, open_session
from common.codec import decode_estop, encode_ack
from common.model_settings import Encoder
from common.policy_kind import PolicyKind
from services.actor.settings import ActorServiceSettings, EstopSettings
from services.monitor.settings import MonitorServiceSettings
from services.router import DEFAULT_CONFIG, RouterSettings
from zenoh_helpers import RouterThread, free_port, wait_until

TODAYS_ACTOR_FLAGS = (
    "--run", "--id", "--seed", "--backend", "--scenario", "--traffic", "--truck-scenario", "--settings", "--realtime",
    "--policy", "--runs-dir", "--connect", "--listen", "--zenoh-mode", "--zenoh-config",
)  # fmt: skip


def test_actor_help_documents_every_option():
    text = assert_help_documents(["actor", "--help"], ActorServiceSettings)
    assert all(f"{flag} " in text for flag in TODAYS_ACTOR_FLAGS)
    assert "--std " not in text and "--lanes " not in text  # the noise and the rest of the world: file only


def test_actor_file_then_flags_reach_the_service(tmp_path: Path, monkeypatch):
    got = capture(monkeypatch, services.actor.cli, "drive")
    config = tmp_path / "actor.toml"
    config.write_text(
        'run = "r7"\nseed = 3\npolicy = "branched"\n'
        '[vehicle]\nbackend = "truck-sim"\ntruck_scenario = "cross"\n[vehicle.world]\nlanes = 3\n'
        '[noise]\nstd = 0.1\n[bus]\nconnect = ["tcp/127.0.0.1:1"]\n'
    )
    result = invoke(["actor", "--config", str(config), "--seed", "5", "--id", "truck-2", "--connect", "tcp/127.0.0.1:2", "--realtime", "--encoder", "resnet"])
    assert result.exit_code == 0, result.output
    (s,) = got
    assert (s.run, s.actor_id, s.seed, s.policy, s.encoder, s.runs_dir) == ("r7", "truck-2", 5, "branched", "resnet", "runs")
    assert (s.vehicle.backend, s.vehicle.truck_scenario, s.vehicle.realtime, s.vehicle.world.lanes) == ("truck-sim", "cross", True, 3)
    assert s.noise.std == 0.1 and s.noise.kick_size == 0.15
    assert s.bus.options().connect == ["tcp/127.0.0.1:2"]
    defaults = ActorServiceSettings()
    assert (defaults.vehicle.backend, defaults.vehicle.world.scenario, defaults.policy, defaults.silence_s) == ("highway", "highway", "subgoal", 0.4)


def test_the_policy_and_encoder_choices_are_the_models():
    from common.models import POLICIES, TRUNKS

    assert sorted(PolicyKind) == sorted(POLICIES) and sorted(Encoder) == sorted(TRUNKS)


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--backend", "trucksim"], "'highway', 'truck-sim', 'truck'"),
        (["--truck-scenario", "pedestrians"], "'mixed', 'path', 'pedestrian', 'confront', 'cross'"),
        (["--scenario", "race"], "'highway', 'racetrack'"),
        (["--policy", "subgoals"], "'branched', 'subgoal'"),
        (["--encoder", "resnett"], "'small', 'resnet'"),
        (["--backend", "truck"], "the truck backend needs its settings file"),
    ],
)
def test_actor_refuses_a_bad_choice_before_anything(tmp_path: Path, monkeypatch, args, words):
    got = capture(monkeypatch, services.actor.cli, "drive")
    result = invoke(["actor", "--runs-dir", str(tmp_path / "runs"), *args])
    assert result.exit_code == 2, result.output
    assert words in " ".join(result.output.split())
    assert got == [] and not (tmp_path / "runs").exists()


def test_estop_from_a_file_and_a_flag_reaches_the_actor_and_waits_for_its_acknowledgement(tmp_path: Path):
    assert_help_documents(["estop", "--help"], EstopSettings)
    config = tmp_path / "estop.toml"
    config.write_text(f'run = "r9"\nreason = "drill"\n[bus]\nconnect = ["tcp/127.0.0.1:{free_port()}"]\n')
    key = keys.actor_estop("r9", "car-3")
    asked = []

    def on_query(query):  # the actor's side: brake, then acknowledge
        with query:
            asked.append(query.payload.to_bytes())
            query.reply(query.key_expr, encode_ack("estop/car-3", stored=True, duplicate=False))

    with RouterThread() as router, open_session(router.client_options()) as session, open_session(router.client_options()) as probe:
        queryable = session.declare_queryable(key, on_query)
        # Once a probe from another session is answered, the router routes this key to the queryable.
        assert wait_until(lambda: any(r.ok is not None for r in probe.get(key, payload=b"probe", timeout=0.5)), timeout=5)
        asked.clear()
        start = time.monotonic()
        result = invoke(["estop", "car-3", "--config", str(config), "--connect", router.endpoint])
        took = time.monotonic() - start
        queryable.undeclare()
    assert result.exit_code == 0, result.output
    assert result.output.strip() == "e-stop acknowledged by car-3 (run r9): its vehicle has braked"
    assert len(asked) == 1 and took < 2.0  # one query, answered at once: no waiting out the timeout
    message = decode_estop(asked[0])
    assert (message.actor_id, message.reason) == ("car-3", "drill")


def test_estop_says_when_the_actor_does_not_exist_or_does_not_answer():
    with RouterThread() as router, open_session(router.client_options()) as session:
        start = time.monotonic()
        result = invoke(["estop", "car-9", "--run", "r9", "--timeout", "0.6", "--connect", router.endpoint])
        took = time.monotonic() - start
        assert result.exit_code == 1, result.output
        assert "no actor car-9 in run r9" in " ".join(result.output.split()) and "e-stop sent" not in result.output
        assert 0.6 <= took < 5.0
        # An actor on the bus (its token) that does not answer: sent, but not acknowledged.
        token = declare_alive(session, "r9", "actor", "car-9")
        result = invoke(["estop", "car-9", "--run", "r9", "--timeout", "0.6", "--connect", router.endpoint])
        token.undeclare()
    assert result.exit_code == 1, result.output
    assert "not acknowledged within 0.6 s" in " ".join(result.output.split())


def test_estop_refuses_a_bad_actor_id():
    result = invoke(["estop", "a/b", "--connect", f"tcp/127.0.0.1:{free_port()}"])
    assert result.exit_code == 2 and "actor id" in result.output


def test_monitor_help_file_and_flags(tmp_path: Path, monkeypatch):
    text = assert_help_documents(["monitor", "--help"], MonitorServiceSettings)
    assert all(f"{flag} " in text for flag in ("--viewer", "--viewer-url", "--viewer-port", "--web-port", "--queue-size", "--flush-every", "--id"))
    got = capture(monkeypatch, services.monitor.cli, "watch")
    config = tmp_path / "monitor.toml"
    config.write_text('run = "r5"\n[viewer]\nmode = "serve"\nweb_port = 9191\n[monitor]\nqueue_size = 64\nreport_every_s = 3.0\n')
    result = invoke(["monitor", "--config", str(config), "--runs-dir", str(tmp_path), "--web-port", "9292", "--flush-every", "0.25"])
    assert result.exit_code == 0, result.output
    (s,) = got
    assert (s.run, s.monitor_id, s.viewer.mode, s.viewer.grpc_port, s.viewer.web_port) == ("r5", "main", "serve", 9876, 9292)
    assert s.viewer.log_path == str(tmp_path / "r5" / "monitor-viewer.log")
    assert (s.monitor.queue_size, s.monitor.flush_every_s, s.monitor.report_every_s, s.monitor.flush_rows) == (64, 0.25, 3.0, 2048)


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--viewer", "window"], "'none', 'spawn', 'connect', 'serve'"),
        (["--viewer", "connect"], "viewer connect needs a URL"),
        (["--run", "a b"], "run 'a b' is not"),
        (["--queue-size", "0"], "queue_size must be >= 1"),
    ],
)
def test_monitor_refuses_bad_settings_before_anything(tmp_path: Path, monkeypatch, args, words):
    got = capture(monkeypatch, services.monitor.cli, "watch")
    result = invoke(["monitor", "--runs-dir", str(tmp_path / "runs"), *args])
    assert result.exit_code == 2, result.output
    assert words in " ".join(result.output.split())
    assert got == [] and not (tmp_path / "runs").exists()


def test_router_help_file_and_flags(tmp_path: Path, monkeypatch):
    assert_help_documents(["router", "--help"], RouterSettings)
    got: list[dict] = []
    monkeypatch.setattr(services.router, "run_router", lambda **kwargs: got.append(kwargs))
    config = tmp_path / "router.toml"
    config.write_text('listen = ["tcp/127.0.0.1:7500"]\nconnect = ["tcp/10.0.0.2:7447"]\n')
    assert invoke(["router", "--config", str(config), "--listen", "tcp/127.0.0.1:7501", "--listen", "tcp/127.0.0.1:7502", "--insecure"]).exit_code == 0
    assert invoke(["router", "--secrets", str(tmp_path / "s")]).exit_code == 0
    refused = invoke(["router"])  # neither secrets nor --insecure: nothing starts
    assert refused.exit_code == 2 and "--secrets DIR" in refused.output and "--insecure" in refused.output
    assert got == [
        {"listen": ["tcp/127.0.0.1:7501", "tcp/127.0.0.1:7502"], "config_file": DEFAULT_CONFIG, "connect": ["tcp/10.0.0.2:7447"], "secrets": None},
        {"listen": [], "config_file": DEFAULT_CONFIG, "connect": [], "secrets": tmp_path / "s"},
    ]


def test_version_is_the_installed_distributions():
    pyproject = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())
    result = invoke(["--version"])
    assert result.exit_code == 0
    assert result.stdout == f"lfi {pyproject['project']['version']}\n"
