"""The fixed test bank on real highway-env episodes: its seeds, its determinism, the reference drivers' order,
the numbers a version's line and `lfi evaluate` give, and the paired report over hand-made bank scores."""

import dataclasses
import json
import math

import pytest

from cli_helpers import invoke
from common.bank import TestBank
from common.metrics import RolloutMetrics
from common.seeding import BANK_SEED_BASE, EPISODES_PER_ITERATION, MAX_ITERATION_INDEX, MAX_RUN_SEED, bank_seed, demonstration_seed, iteration_seed
from common.world import WorldSettings
from services.lab.experiments.evaluate import Driver, bank_fields, episode_numbers, pooled, reference_policy, score_bank
from services.lab.experiments.experiment import run_experiment
from services.learner.run import format_summary
from services.learner.settings import ExperimentSettings, LearnerSettings

HIGHWAY = ExperimentSettings().resolved()
SHORT = TestBank(episodes=2, episode_seconds=20.0)


def test_bank_seeds_lie_above_every_demonstration_and_iteration_seed():
    assert [bank_seed(i) for i in range(3)] == [BANK_SEED_BASE, BANK_SEED_BASE + 1, BANK_SEED_BASE + 2]
    # the largest training episode seed: the largest run seed, the last iteration index, its last episode
    highest = iteration_seed(MAX_RUN_SEED - 1, MAX_ITERATION_INDEX - 1) + EPISODES_PER_ITERATION - 1
    assert highest < bank_seed(0) and demonstration_seed(MAX_RUN_SEED - 1) + EPISODES_PER_ITERATION - 1 < bank_seed(0)
    assert bank_seed(EPISODES_PER_ITERATION - 1) < 2**63  # still an int64 seed
    for bad in (lambda: bank_seed(-1), lambda: bank_seed(EPISODES_PER_ITERATION), lambda: iteration_seed(MAX_RUN_SEED, 0), lambda: iteration_seed(0, -1)):
        with pytest.raises(ValueError):
            bad()
    with pytest.raises(ValueError):
        iteration_seed(0, MAX_ITERATION_INDEX)


@pytest.fixture(scope="module")
def scores():
    """Each reference driver on two 20 s highway bank episodes, with each episode's first features."""
    out = {}
    for driver in Driver:
        first: list = []
        on_step = lambda info, first=first: first.append(info["features"]) if info["features"].step == 0 else None  # noqa: E731
        out[driver] = (score_bank(HIGHWAY, SHORT, reference_policy(driver, HIGHWAY.overseer), on_step=on_step), first)
    return out


def test_a_bank_episode_is_the_same_whatever_drove_before_and_for_every_driver(scores):
    constant, first = scores[Driver.constant]
    # the same driver again, the episodes the other way round and after another driver's: the same numbers
    again = score_bank(HIGHWAY, SHORT, reference_policy(Driver.constant, HIGHWAY.overseer), indices=[1, 0])
    assert again["episodes"][::-1] == constant["episodes"]
    assert [e["seed"] for e in constant["episodes"]] == [bank_seed(0), bank_seed(1)]
    # every driver starts each episode in the same traffic
    for driver in (Driver.expert_brake, Driver.expert):
        assert scores[driver][1] == first
    assert first[0] != first[1]


def test_the_reference_drivers_order_on_a_short_bank(scores):
    p = {d: s["pooled"] for d, (s, _) in scores.items()}
    for d, (s, _) in scores.items():
        for e in [*s["episodes"], p[d]]:
            assert sum(e["takeovers_by_cause"].values()) == e["takeovers"], d
            assert e["interventions_per_km"] == pytest.approx(e["takeovers"] / (e["autonomous_distance"] / 1000))
        assert p[d]["failures"] == 0 and p[d]["sim_time"] == pytest.approx(40.0)
    # straight on a straight highway: the constant's takeovers are the brake's but one (handed back in a lane change's
    # heading, driving straight on leaves the lane); the expert's brake takes the brake's away
    assert p[Driver.constant]["takeovers_by_cause"]["collision"] == p[Driver.constant]["takeovers"] - 1 == 3
    assert p[Driver.expert_brake]["takeovers_by_cause"]["collision"] < p[Driver.constant]["takeovers_by_cause"]["collision"]
    assert p[Driver.expert]["takeovers"] < p[Driver.constant]["takeovers"]
    assert p[Driver.expert]["distance_without_intervention"] > p[Driver.constant]["distance_without_intervention"]
    assert p[Driver.constant]["takeovers_per_min"] == pytest.approx(p[Driver.constant]["takeovers"] / (p[Driver.constant]["autonomous_time"] / 60))


def _episode(autonomous_distance, takeovers, failures=0, lane_changes=None, causes=None):
    m = RolloutMetrics(
        steps=100, sim_time=20.0, distance=autonomous_distance + 50.0, autonomous_time=18.0, autonomous_distance=autonomous_distance,
        takeovers=takeovers, takeover_steps=10, episodes=1, crashes=failures,
    )  # fmt: skip
    return episode_numbers(0, m, "crash" if failures else "time_limit", causes or {"departure": 0, "collision": takeovers}, lane_changes)


def test_pooled_numbers_and_a_lines_bank_fields_from_hand_made_episodes():
    episodes = [
        _episode(400.0, 1, lane_changes={"commanded": 2, "completed": 1, "abandoned": 1}),
        _episode(600.0, 3, failures=1, lane_changes={"commanded": 3, "completed": 2, "abandoned": 0}, causes={"departure": 1, "collision": 2}),
    ]
    p = pooled(episodes)
    assert p["distance_without_intervention"] == pytest.approx(1000.0 / 5) and p["distance_without_intervention_or_failure"] == pytest.approx(1000.0 / 6)
    assert p["interventions_per_km"] == pytest.approx(4.0) and p["takeovers_per_min"] == pytest.approx(4 / 0.6)
    assert p["takeovers_by_cause"] == {"departure": 1, "collision": 3} and p["failures"] == 1
    assert p["lane_changes"] == {"commanded": 5, "completed": 3, "abandoned": 1} and p["lane_change_success"] == pytest.approx(0.75)
    line = bank_fields({"episodes": episodes, "pooled": p}, "k")
    assert line["bank_episode_autonomous_distance"] == [400.0, 600.0] and line["bank_episode_takeovers"] == [1, 3] and line["bank_episode_failures"] == [0, 1]
    assert line["bank_interventions_per_km"] == pytest.approx(4.0) and line["bank_episodes"] == 2
    assert pooled([_episode(0.0, 0)])["interventions_per_km"] is None and pooled([_episode(5.0, 0)])["lane_change_success"] is None


def test_a_runs_lines_carry_its_versions_bank_scores_and_lfi_evaluate_repeats_them(tmp_path):
    tiny = TestBank(episodes=2, episode_seconds=8.0)

    def settings(name, seed):
        return ExperimentSettings(
            run=name, runs_dir=str(tmp_path), k=3, iterations=1, bc_minutes=0.2, minutes_per_iteration=0.1, seed=seed,
            world=WorldSettings(scenario="racetrack"), learner=LearnerSettings(bc_steps=4, batch_size=8, threads=1), bank=tiny,
        )  # fmt: skip

    (line,) = run_experiment(settings("a", 1))
    assert line["bank_episodes"] == 2 and len(line["bank_episode_distance_without_intervention"]) == 2
    assert line["bank_autonomous_time"] + 0 <= 16.0 + 1e-9 and line["sim_time"] == pytest.approx(6.0)  # the drive's numbers stay its own
    assert "bank dist m" in format_summary([line])
    cache = tmp_path / "bank-references.json"
    kept = json.loads(cache.read_text())
    assert list(kept) == [line["bank_key"]] and sorted(kept[line["bank_key"]]["drivers"]) == sorted(d.value for d in Driver)
    # another seed of the same world, overseer and bank: the same key, the references not scored again
    written = cache.stat().st_mtime_ns
    (other,) = run_experiment(settings("b", 2))
    assert other["bank_key"] == line["bank_key"] and cache.stat().st_mtime_ns == written
    # lfi evaluate on the run: its latest version (0) gives the line's bank numbers
    result = invoke(["evaluate", str(tmp_path / "a"), "--episodes", "2", "--episode-seconds", "8", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout.splitlines()[-1])
    assert out["version"] == 0 and out["bank_key"] == line["bank_key"]
    assert [e["distance_without_intervention"] for e in out["episodes"]] == line["bank_episode_distance_without_intervention"]
    assert out["pooled"]["takeovers"] == line["bank_takeovers"]
    # a reference driver on the run's world, the table; a version that is not kept is refused
    table = invoke(["evaluate", str(tmp_path / "a"), "--driver", "expert-brake", "--episodes", "2", "--episode-seconds", "8"])
    assert table.exit_code == 0 and "dist w/o int. m" in table.stdout and "all |" in table.stdout
    # straight on the empty racetrack: every takeover of the constant is the steering's
    constant = kept[line["bank_key"]]["drivers"]["constant"]["pooled"]
    assert constant["takeovers_by_cause"]["departure"] == constant["takeovers"] > 0 and math.isfinite(constant["distance_without_intervention"])
    assert invoke(["evaluate", str(tmp_path / "a"), "--version", "7"]).exit_code == 2
    assert invoke(["evaluate"]).exit_code == 2


def test_bank_settings_are_options_of_the_experiment():
    s = dataclasses.replace(HIGHWAY, bank=TestBank(episodes=0))
    assert s.bank.episodes == 0
    with pytest.raises(ValueError):
        TestBank(episodes=-1)


def test_a_reference_driver_scored_in_a_second_process_scores_as_it_does_here(scores, tmp_path):
    """`lfi up` scores the reference drivers in `lfi evaluate` processes beside its own: the same numbers,
    and a driver whose process fails is left out for the caller to score itself."""
    from common.settings import CONFIG_NAME, dump
    from services.lab.launcher.up import score_references_apart

    dump(ExperimentSettings(), tmp_path / CONFIG_NAME)
    apart = score_references_apart(tmp_path, SHORT, ["constant"])
    assert apart == {"constant": scores[Driver.constant][0]}
    assert score_references_apart(tmp_path / "no-such-run", SHORT, ["constant"]) == {}
