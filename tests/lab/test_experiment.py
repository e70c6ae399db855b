"""`lfi experiment` end to end on a tiny budget: files, determinism, resume, a rerun from the config it wrote."""

import json
import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from common.bank import TestBank
from common.driving import DRIVER_EXPERT
from common.oversight import overseer_profile
from common.settings import build
from common.world import WorldSettings
from services.cli import app
from services.lab.experiments.experiment import run_experiment
from services.lab.experiments.recording import load_steps, read_losses
from services.learner.dataset import SegmentStore
from services.learner.settings import ExperimentSettings, LearnerSettings

TIMING = {"drive_s", "train_s", "samples_per_s"}


def settings(tmp_path, name, iterations=2, **kw):
    kw = {"world": WorldSettings(scenario="racetrack"), "bank": TestBank(episodes=0), **kw}
    return ExperimentSettings(
        run=name,
        runs_dir=str(tmp_path),
        policy="subgoal",
        collect="lbb",
        k=3,
        iterations=iterations,
        minutes_per_iteration=0.25,
        bc_minutes=0.25,
        seed=5,
        learner=LearnerSettings(bc_steps=4, steps_per_iteration=3, batch_size=8, threads=1),
        **kw,
    )


def stable(lines):
    out = []
    for line in lines:
        line = {k: v for k, v in line.items() if k not in TIMING}
        out.append(line)
    return out


def ids(run_dir):
    with SegmentStore(run_dir / "dataset") as store:
        return list(store.ids())


def test_tiny_run_writes_results_and_is_reproducible(tmp_path):
    a = run_experiment(settings(tmp_path, "a"))
    b = run_experiment(settings(tmp_path, "b"))
    assert [line["iteration"] for line in a] == [0, 1] and [line["policy_version"] for line in a] == [0, 1]
    run_dir = tmp_path / "a"
    on_disk = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert on_disk == a
    config = tomllib.loads((run_dir / "config.toml").read_text())
    assert config["policy"] == "subgoal" and config["backtrack"]["mode"] == "lbb" and config["learner"]["k"] == 3
    assert build(ExperimentSettings, config=run_dir / "config.toml") == settings(tmp_path, "a").resolved()
    assert (run_dir / "checkpoints" / "latest.pt").exists()
    assert a[0]["sim_time"] == pytest.approx(15.0) and a[0]["frames_added"] > 0
    assert a[1]["dataset_frames"] == a[0]["dataset_frames"] + a[1]["frames_added"]
    # LbB keeps every step the expert drove, and labels more than those (the backtracked and post-intervention steps)
    assert all(line["expert_frames"] == line["takeover_steps"] <= line["frames_added"] for line in a)
    assert set(a[1]["losses"]) == {"loss", "bottom_subgoal", "bottom_goal", "triplet"}
    assert a[1]["d_plus"] >= 0 and a[1]["d_minus"] >= 0
    # what the report reads: each drive's steps and each round's loss curve
    for line in a:
        steps = load_steps(run_dir / "steps" / f"iter-{line['iteration']}.npz")
        assert steps["episode"].size == line["steps"]
        assert int(steps["takeover_start"].sum()) == line["takeovers"] and int(steps["failure"].sum()) == line["failures"]
        assert int((steps["driver"] == DRIVER_EXPERT).sum()) == line["takeover_steps"]
        assert (np.isnan(steps["subgoal_distance"]) == (steps["step"] < 3)).all()  # k = 3 steps of each episode before the first
        # the diagnostics: where the policy drove, its steering reached the wheels held to the
        # overseer's assumed rate (services/actor/steering_limit.py: at most 0.04 of full lock a
        # step at the racetrack's 10 m/s), every takeover follows a danger flag, and the corridor
        # holds the car at every step it judged
        policy = (steps["driver"] != DRIVER_EXPERT) & (steps["step"] > 0)
        change = np.abs(np.diff(steps["applied_steer"], prepend=0.0))[policy]
        assert change.max() <= 0.045 and np.abs(steps["applied_steer"] - steps["policy_steer"])[policy].max() > 0
        starts = np.flatnonzero(steps["takeover_start"])
        assert all(steps["danger"][max(0, t - 5) : t + 1].any() for t in starts if steps["step"][t] > 0)
        assert (steps["corridor_lo"] < steps["corridor_hi"]).all() and (steps["speed"] > 0).all()
    bc_curve, round_1 = read_losses(run_dir / "losses" / "v0.jsonl"), read_losses(run_dir / "losses" / "v1.jsonl")
    assert [x["step"] for x in bc_curve] == [4] and [x["step"] for x in round_1] == [3]  # every 25 steps, and the rest
    assert round_1[0]["loss"] == pytest.approx(a[1]["losses"]["loss"])  # the round's mean
    # the fit of the last version to its own labels, read from copies (the run is not written)
    from services.lab.experiments.action_fit import action_fit

    before = sorted(p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file())
    fit = action_fit(run_dir, batches=2, batch_size=8)
    assert fit["version"] == 1 and 0.0 <= fit["brake_rate"] <= 1.0 and fit["steer_variance"] >= 0.0 and fit["steer_r2"] <= 1.0
    assert sorted(p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()) == before
    # same seed, same everything (timings aside)
    assert stable(a) == stable(b)
    assert ids(run_dir) == ids(tmp_path / "b") and len(set(ids(run_dir))) == len(ids(run_dir))


def test_the_pybullet_truck_drives_an_experiment_and_the_real_one_is_refused(tmp_path):
    truck = settings(tmp_path, "truck", iterations=1, backend="truck-sim", truck_scenario="cross", overseer=overseer_profile("truck"))
    (line,) = run_experiment(truck)
    config = tomllib.loads((tmp_path / "truck" / "config.toml").read_text())
    assert config["learner"]["model"]["n_commands"] == 4 and config["truck_scenario"] == "cross"
    assert line["sim_time"] == pytest.approx(15.0) and line["steps"] == 75  # 5 Hz
    with pytest.raises(ValueError, match="backend must be one of"):
        run_experiment(settings(tmp_path, "real", backend="truck"))
    with pytest.raises(ValueError, match="applies to highway-env only"):
        run_experiment(settings(tmp_path, "hz", backend="truck-sim", world=WorldSettings(policy_hz=4.0)))


def test_resume_continues_where_the_run_stopped(tmp_path):
    full = run_experiment(settings(tmp_path, "full", iterations=3))
    run_experiment(settings(tmp_path, "cut", iterations=2))
    with pytest.raises(FileExistsError):
        run_experiment(settings(tmp_path, "cut", iterations=3))
    resumed = run_experiment(settings(tmp_path, "cut", iterations=3), resume=True)
    assert stable(resumed) == stable(full)
    assert ids(tmp_path / "cut") == ids(tmp_path / "full")


def test_a_run_reruns_exactly_from_the_config_it_wrote(tmp_path):
    tiny = ["--scenario", "racetrack", "--iterations", "2", "--minutes-per-iteration", "0.2", "--bc-minutes", "0.2",
            "--bc-steps", "4", "--train-steps", "3", "--batch-size", "8", "--threads", "1", "--k", "3", "--seed", "5", "--bank-episodes", "0"]  # fmt: skip
    runner = CliRunner()
    first = runner.invoke(app, ["experiment", "--runs-dir", str(tmp_path), "--run", "first", *tiny])
    assert first.exit_code == 0, first.output
    assert "iter | version" in first.output
    config = tmp_path / "first" / "config.toml"
    again = runner.invoke(app, ["experiment", "--config", str(config), "--run", "again"])
    assert again.exit_code == 0, again.output
    lines = {run: [json.loads(x) for x in (tmp_path / run / "metrics.jsonl").read_text().splitlines()] for run in ("first", "again")}
    assert [line["iteration"] for line in lines["first"]] == [0, 1] and lines["first"][0]["sim_time"] == pytest.approx(12.0)
    assert stable(lines["again"]) == stable(lines["first"])
    # the rerun's config is the first's but for the run's name
    first_config, again_config = (tomllib.loads((tmp_path / run / "config.toml").read_text()) for run in ("first", "again"))
    assert again_config == {**first_config, "run": "again"}
    assert first_config["world"]["scenario"] == "racetrack" and first_config["learner"]["bc_steps"] == 4
    # the same run name again is refused, as ever
    assert runner.invoke(app, ["experiment", "--config", str(config)]).exit_code == 2


@pytest.mark.parametrize(
    ("option", "typo", "choices"),
    [
        ("--policy", "subgoals", "'branched', 'subgoal'"),
        ("--collect", "lbbb", "'demo', 'col', 'lbb'"),
        ("--scenario", "race", "'highway', 'racetrack'"),
        ("--backend", "trucksim", "'highway', 'truck-sim', 'truck'"),
    ],
)
def test_a_typo_in_a_choice_exits_2_naming_the_choices_and_creates_nothing(tmp_path, option, typo, choices):
    result = CliRunner().invoke(app, ["experiment", option, typo, "--runs-dir", str(tmp_path / "runs")], env={"COLUMNS": "200"})
    assert result.exit_code == 2
    assert repr(typo) in result.output and choices in result.output
    assert not (tmp_path / "runs").exists()
