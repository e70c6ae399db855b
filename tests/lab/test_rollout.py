"""A deliberately poor driver under the delayed overseer, on real highway-env episodes."""

import dataclasses
import json

import pytest

import services.lab.experiments.cli
from cli_helpers import assert_help_documents, invoke
from common.metrics import RolloutMetrics
from common.oversight import DelaySettings, OverseerSettings, overseer_profile
from common.world import WorldSettings
from services.actor.policies import SCRIPTED
from services.lab.experiments.rollout import RolloutSettings, RolloutSweep, ScriptedDriver, rollout


def run(scenario, policy, delay, minutes, seed=0):
    return rollout(
        RolloutSettings(
            world=WorldSettings(scenario=scenario, seed=seed),
            overseer=OverseerSettings(delay=DelaySettings(seconds=delay)),
            policy=policy,
            minutes=minutes,
        )
    )


@pytest.mark.parametrize("scenario", ["racetrack", "highway"])
def test_nothing_gets_past_the_default_overseer(scenario):
    m = run(scenario, "zero", delay=0.5, minutes=1.5)
    assert m.sim_time == pytest.approx(90.0)
    assert m.crashes == 0 and m.departures == 0
    assert m.takeovers >= 3 and 0 < m.takeover_steps < m.steps
    # what each mode keeps: demo everything, col the expert's steps, lbb those plus their windows
    assert m.kept["demo"] == m.steps
    assert m.kept["col"] == m.takeover_steps
    assert m.takeover_steps < m.kept["lbb"] <= m.steps


def test_a_slow_overseer_lets_failures_through_though_it_steps_in_longer():
    # p_c looks as far ahead as the delay reaches, so a slower overseer keeps control longer;
    # a bend it cannot see coming still outruns a 1.6 s reaction.
    fast, slow = run("racetrack", "zero", 0.5, 1.0), run("racetrack", "zero", 1.5, 1.0)
    assert fast.departures == 0 and slow.departures > 0
    assert slow.takeover_steps > fast.takeover_steps


def test_a_wandering_driver_gets_many_takeovers_and_lbb_keeps_their_windows():
    # Random steering in a bend outruns a 0.6 s reaction (see the README's rollout table);
    # what must hold is that every dangerous stretch got an expert, and lbb keeps more than col.
    m = run("racetrack", "random", 0.5, 1.0)
    assert m.takeovers >= 10 and m.kept["col"] == m.takeover_steps < m.kept["lbb"]


# -- the command line: options from RolloutSweep, a file under the flags ----------------------


def captured_rollouts(monkeypatch) -> list:
    got: list = []

    def fake(settings):
        got.append(settings)
        return RolloutMetrics(steps=1, sim_time=settings.minutes * 60)

    monkeypatch.setattr(services.lab.experiments.cli, "rollout", fake)
    return got


def test_rollout_help_documents_every_option():
    text = assert_help_documents(["rollout", "--help"], RolloutSweep)
    assert all(
        f"{flag} " in text
        for flag in (
            "--scenario",
            "--backend",
            "--truck-scenario",
            "--policy",
            "--minutes",
            "--delay",
            "--jitter",
            "--seed",
            "--traffic",
            "--m",
            "--k",
            "--json",
        )
    )


def test_rollout_defaults_are_todays(monkeypatch):
    got = captured_rollouts(monkeypatch)
    result = invoke(["rollout", "--json"])
    assert result.exit_code == 0, result.output
    assert [json.loads(line)["delay_s"] for line in result.stdout.splitlines()] == [0.0, 0.5, 1.5]
    assert [s.overseer.delay.seconds for s in got] == [0.0, 0.5, 1.5]
    s = got[0]
    assert (s.world.scenario, s.world.seed, s.world.traffic, s.backend, s.policy, s.minutes) == ("racetrack", 0, None, "highway", "zero", 3.0)
    assert (s.backtrack.m, s.backtrack.k, s.overseer.delay.jitter) == (5, 5, 0.0)
    assert dataclasses.replace(s.overseer, delay=DelaySettings()) == overseer_profile("car")


def test_rollout_file_then_flags_and_the_backends_profile(tmp_path, monkeypatch):
    got = captured_rollouts(monkeypatch)
    config = tmp_path / "rollout.toml"
    config.write_text(
        'delays = [0.3]\n[rollout]\nbackend = "truck-sim"\nminutes = 0.5\n[rollout.world]\nseed = 4\n'
        "[rollout.backtrack]\nm = 3\n[rollout.overseer.danger]\nmin_gap_m = 1.0\n"
    )
    result = invoke(["rollout", "--config", str(config), "--delay", "0.2", "--delay", "0.9", "--jitter", "0.1", "--k", "2", "--truck-scenario", "cross"])
    assert result.exit_code == 0, result.output
    assert result.stdout.startswith("truck-sim cross, zero driver\n")
    assert [s.overseer.delay.seconds for s in got] == [0.2, 0.9]  # the flags' sweep, not the file's
    s, truck = got[1], overseer_profile("truck")
    assert (s.backend, s.truck_scenario, s.minutes, s.world.seed, s.world.scenario) == ("truck-sim", "cross", 0.5, 4, "racetrack")
    assert (s.backtrack.m, s.backtrack.k, s.overseer.delay.jitter, s.overseer.danger.min_gap_m) == (3, 2, 0.1, 1.0)
    assert (s.overseer.danger.min_policy_s, s.overseer.danger.side_margin_m, s.overseer.handback_clearance_m) == (1.5, 0.2, 0.6)  # the truck profile
    assert s.overseer.expert == truck.expert


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--backend", "trucksim"], "'trucksim' is not one of 'highway', 'truck-sim'"),
        (["--backend", "truck"], "'truck' is not one of 'highway', 'truck-sim'"),
        (["--policy", "zeros"], "'zero', 'random'"),
        (["--scenario", "highways"], "'highway', 'racetrack'"),
    ],
)
def test_rollout_refuses_a_bad_choice_before_driving(monkeypatch, args, words):
    got = captured_rollouts(monkeypatch)
    result = invoke(["rollout", *args])
    assert result.exit_code == 2, result.output
    assert words in " ".join(result.output.split())
    assert got == []


def test_the_scripted_drivers_offered_are_the_actors():
    # and the clean expert, the rollout's own: it drives on the overseer's privileged features
    assert [d.value for d in ScriptedDriver] == [*SCRIPTED, "expert"]


def test_a_short_sweep_drives_once_per_delay():
    result = invoke(["rollout", "--minutes", "0.05", "--delay", "0", "--delay", "1.5", "--json"])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["delay_s"] for r in rows] == [0.0, 1.5]
    assert all(r["sim_time"] == pytest.approx(3.0) and r["kept"]["demo"] == r["steps"] == 15 for r in rows)


@pytest.mark.parametrize("scenario", ["racetrack", "highway"])
def test_the_clean_expert_is_rarely_taken_over_and_never_fails(scenario):
    # the overseer's own expert driving: a takeover is a false alarm; a scripted poor driver gets many more
    expert, poor = run(scenario, "expert", delay=0.5, minutes=1.0), run(scenario, "random", delay=0.5, minutes=1.0)
    assert expert.crashes + expert.departures == 0
    assert expert.takeovers <= 4 and expert.takeover_steps < 0.15 * expert.steps
    assert poor.takeover_steps > 3 * max(expert.takeover_steps, 1)
