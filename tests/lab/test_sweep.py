"""`lfi sweep`: the grid and its cells' names, shards, and a sweep killed with SIGKILL mid-cell that resumes exactly."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.settings import SettingsError
from services.lab.experiments.experiment import run_experiment
from services.lab.experiments.names import experiment_settings, key, label
from services.lab.experiments.recording import load_steps
from services.lab.experiments.sweep import Cell, cell_settings, grid_cells, parse_assignment, parse_axes, parse_shard, prepare_cell, shard
from services.learner.run import read_metrics

REPO = Path(__file__).resolve().parents[2]
TIMING = {"drive_s", "train_s", "samples_per_s"}
TINY = [
    "iterations=2",
    "bc-minutes=0.3",
    "minutes_per_iteration=0.3",
    "bc-steps=4",
    "learner.steps_per_iteration=3",
    "batch-size=8",
    "k=3",
    "loss_log_every=2",
    "scenario=racetrack",
    "bank-episodes=0",
]


def test_cells_are_named_by_their_axes_policy_and_collection_first_seed_last():
    axes = parse_axes(["seed=0,1", "policy=branched,subgoal", "collect=demo,col,lbb", "overseer.delay.seconds=0.5,1.0"])
    cells = grid_cells(axes, [("scenario", "highway")])
    assert len(cells) == 2 * 2 * 3 * 2
    assert cells[0].name == "branched-demo-d0.5-s0"
    assert cells[-1].name == "subgoal-lbb-d1-s1"
    assert len({c.name for c in cells}) == 24
    assert cells[0].axes == ("policy", "collect", "overseer.delay.seconds", "seed")  # by dotted key
    s = experiment_settings(cells[-1].assignments)
    assert (s.policy, s.collect, s.seed, s.overseer.delay.seconds, s.world.scenario) == ("subgoal", "lbb", 1, 1.0, "highway")
    # a nested setting by its dotted key or by its option name, labelled by the option name
    for name in ("learner.lr", "lr", "--lr"):
        (cell,) = grid_cells(parse_axes([f"{name}=1e-4"]))
        assert cell.name == "lr0.0001" and cell.assignments == (("learner.lr", "1e-4"),)
        assert experiment_settings(cell.assignments).learner.lr == 1e-4
    assert label("k", "15") == "k15" and label("world.policy_hz", "4") == "hz4" and label("scenario", "highway") == "highway"
    # option names with dashes or underscores alike; values typed as the option's
    assert key("bc-steps") == key("bc_steps") == "learner.bc_steps" and key("minutes-per-iteration") == "minutes_per_iteration"
    s = experiment_settings([parse_assignment(spec) for spec in TINY + ["negatives=target", "record-steps=false", "traffic=7"]])
    assert (s.bc_minutes, s.learner.bc_steps, s.learner.steps_per_iteration, s.learner.batch_size, s.k) == (0.3, 4, 3, 8, 3)
    assert (s.learner.negatives.value, s.record_steps, s.world.traffic, s.world.scenario) == ("target", False, 7, "racetrack")


def test_the_backend_brings_its_overseer_profile_and_later_settings_land_on_it():
    from common.oversight import overseer_profile

    truck = overseer_profile("truck")
    s = experiment_settings([("overseer.danger.ttc_s", "4"), ("backend", "truck-sim"), ("truck_scenario", "cross")])
    assert (s.backend, s.truck_scenario, s.overseer.danger.ttc_s) == ("truck-sim", "cross", 4.0)
    assert s.overseer.danger.min_policy_s == truck.danger.min_policy_s != overseer_profile("car").danger.min_policy_s
    assert s.overseer.handback_clearance_m == truck.handback_clearance_m


def test_bad_grids_are_refused_with_the_reason():
    with pytest.raises(SettingsError, match="no setting 'learner.nope'"):
        grid_cells(parse_axes(["learner.nope=1,2"]))
    with pytest.raises(SettingsError, match="no setting 'bc-stepz'; did you mean bc-steps"):
        parse_assignment("bc-stepz=3")
    with pytest.raises(SettingsError, match="overseer.delay.seconds=soon: Expected `float`, got `str`"):
        grid_cells(parse_axes(["overseer.delay.seconds=0.5,soon"]))
    with pytest.raises(SettingsError, match="learner.batch_size=8.5: Expected `int`"):
        grid_cells([], [("batch-size", "8.5")])
    with pytest.raises(SettingsError, match="learner.negatives=far: Invalid enum value 'far'"):
        grid_cells(parse_axes(["negatives=near,far"]))
    with pytest.raises(SettingsError, match="world.scenario=moon: Invalid enum value 'moon'"):
        grid_cells(parse_axes(["scenario=highway,moon"]))
    with pytest.raises(SettingsError, match="backend must be one of"):
        grid_cells([], [("backend", "truck")])
    with pytest.raises(SettingsError, match="truck_scenario=moon: Invalid enum value 'moon'"):
        grid_cells([], [("backend", "truck-sim"), ("truck-scenario", "moon")])
    with pytest.raises(SettingsError, match="more than once"):
        grid_cells(parse_axes(["overseer.delay.seconds=0.5,1"]), [("overseer.delay.seconds", "2")])
    with pytest.raises(SettingsError, match="more than once"):
        grid_cells(parse_axes(["lr=1e-3,1e-4"]), [("learner.lr", "1e-3")])  # one setting, two names
    with pytest.raises(SettingsError, match=r"set by the sweep \(runs/<sweep>/<cell>\)"):
        grid_cells([], [("run", "x")])
    with pytest.raises(SettingsError, match=r"set by the sweep \(--threads\)"):
        grid_cells([], [("threads", "4")])
    with pytest.raises(SettingsError, match=r"overseer.seed=3: the experiment derives overseer.seed from its other settings \(it would run with 0\)"):
        grid_cells(parse_axes(["overseer.seed=3,7"]))
    with pytest.raises(SettingsError, match="no setting 'learner.k'"):  # derived, and no setting of any file
        grid_cells(parse_axes(["learner.k=3,7"]))
    with pytest.raises(SettingsError, match="0 <= I < N"):
        parse_shard("3/3")


def test_the_command_lists_its_cells_and_refuses_a_bad_name_with_exit_2(tmp_path):
    from typer.testing import CliRunner

    from services.cli import app

    base = ["sweep", "sw", "--runs-dir", str(tmp_path), "--list"]
    listed = CliRunner().invoke(app, base + ["--grid", "policy=branched,subgoal", "--grid", "lr=1e-3,1e-4", "--set", "scenario=highway"])
    assert listed.exit_code == 0, listed.output
    assert listed.output.split() == ["branched-lr0.001", "new", "branched-lr0.0001", "new", "subgoal-lr0.001", "new", "subgoal-lr0.0001", "new"]
    bad = CliRunner().invoke(app, base + ["--grid", "bc-stepz=1,2"])
    assert bad.exit_code == 2 and "no setting 'bc-stepz'; did you mean bc-steps" in bad.output


def test_shards_together_cover_the_grid_exactly_once():
    cells = grid_cells(parse_axes(["policy=branched,subgoal", "collect=demo,col,lbb", "seed=0,1,2,3,4"]))
    for n in (1, 2, 3, 7):
        parts = [shard(cells, i, n) for i in range(n)]
        names = [c.name for part in parts for c in part]
        assert sorted(names) == sorted(c.name for c in cells) and len(names) == 30
        assert max(map(len, parts)) - min(map(len, parts)) <= 1
    # deterministic: the same command gives each shard the same cells
    again = grid_cells(parse_axes(["policy=branched,subgoal", "collect=demo,col,lbb", "seed=0,1,2,3,4"]))
    assert [c.name for c in shard(again, 1, 3)] == [c.name for c in shard(cells, 1, 3)]


def test_a_cell_that_exists_with_other_settings_is_refused(tmp_path):
    cell = Cell("subgoal-s0", (("seed", "0"),))
    prepare_cell(cell_settings("sw", str(tmp_path), cell, threads=1), cell)
    other = Cell("subgoal-s0", (("seed", "0"), ("lr", "1e-3")))
    with pytest.raises(SettingsError, match=r"learner.lr: 0.0003 -> 0.001"):
        prepare_cell(cell_settings("sw", str(tmp_path), other, threads=1), other)
    assert prepare_cell(cell_settings("sw", str(tmp_path), cell, threads=2), cell) == "new"  # threads are not identity
    banked = Cell("subgoal-s0", (("seed", "0"), ("bank-episodes", "2")))
    assert prepare_cell(cell_settings("sw", str(tmp_path), banked, threads=1), banked) == "new"  # nor is the test bank: it trains nothing


def _sweep(tmp_path, name, seeds):
    argv = [sys.executable, "-m", "services.cli", "sweep", name, "--runs-dir", str(tmp_path), "--grid", f"seed={seeds}", "--jobs", "1", "--threads", "1"]
    for spec in TINY:
        argv += ["--set", spec]
    return argv


def _stable(lines):
    return [{k: v for k, v in line.items() if k not in TIMING} for line in lines]


def _kill_when_driving(process, cell_dir: Path, timeout_s: float = 120.0) -> None:
    """SIGKILL the sweep and its cell once the cell has a checkpoint and has stored data after it (mid-drive)."""
    log = cell_dir / "dataset" / "segments.log"
    size_at_checkpoint = None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if size_at_checkpoint is None and (cell_dir / "checkpoints" / "latest.pt").exists():
            size_at_checkpoint = log.stat().st_size
        elif size_at_checkpoint is not None and log.stat().st_size > size_at_checkpoint:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            return
        assert process.poll() is None, "the sweep ended before it could be killed"
        time.sleep(0.01)
    os.killpg(process.pid, signal.SIGKILL)
    pytest.fail("the cell never stored data after its first checkpoint")


def test_a_sweep_killed_mid_cell_skips_finished_cells_and_resumes_the_cut_one_exactly(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("SDL_VIDEODRIVER", None)
    # The reference: the same cell, uninterrupted, in this process.
    (reference_cell,) = grid_cells(parse_axes(["seed=1"]), [parse_assignment(spec) for spec in TINY])
    settings = cell_settings("reference", str(tmp_path), reference_cell, threads=1)
    prepare_cell(settings, reference_cell)
    reference = run_experiment(settings, resume=True)

    process = subprocess.Popen(_sweep(tmp_path, "cut", "0,1"), cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    cut = tmp_path / "cut" / "s1"
    _kill_when_driving(process, cut)
    finished_before = (tmp_path / "cut" / "s0" / "metrics.jsonl").stat().st_mtime_ns
    assert len(read_metrics(cut / "metrics.jsonl")) < 2

    out = subprocess.run(_sweep(tmp_path, "cut", "0,1"), cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "s0: finished before, skipped" in out.stdout
    assert "s1: resumed at iteration" in out.stdout and "2/2 cells done" in out.stdout
    assert (tmp_path / "cut" / "s0" / "metrics.jsonl").stat().st_mtime_ns == finished_before

    resumed = read_metrics(cut / "metrics.jsonl")
    assert _stable(resumed) == _stable(reference)
    assert resumed[-1]["frames_added"] > 0 and resumed[-1]["dataset_frames"] == reference[-1]["dataset_frames"]
    ref_dir = tmp_path / "reference" / "s1"
    for i in range(2):
        a, b = load_steps(cut / "steps" / f"iter-{i}.npz"), load_steps(ref_dir / "steps" / f"iter-{i}.npz")
        assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    for v in range(2):
        assert (cut / "losses" / f"v{v}.jsonl").read_text() == (ref_dir / "losses" / f"v{v}.jsonl").read_text()
    assert json.loads((cut / "cell.json").read_text())["settings"] == json.loads((ref_dir / "cell.json").read_text())["settings"]


def test_a_slurm_array_task_takes_its_shard_from_the_environment():
    from services.lab.experiments.sweep import slurm_shard

    assert slurm_shard({}) == "0/1"
    assert slurm_shard({"SLURM_ARRAY_TASK_ID": "2", "SLURM_ARRAY_TASK_COUNT": "3"}) == "2/3"
    assert slurm_shard({"SLURM_ARRAY_TASK_ID": "5", "SLURM_ARRAY_TASK_COUNT": "4", "SLURM_ARRAY_TASK_MIN": "3"}) == "2/4"  # --array=3-6


def test_two_slurm_array_tasks_run_their_shards_into_one_sweep_and_report_it_whole(tmp_path):
    """docs/sweeps.md's job array in small: two processes at once, each told only its
    SLURM_ARRAY_TASK_ID of SLURM_ARRAY_TASK_COUNT, run their halves of a 2 policies x 2 seeds
    grid into one sweep folder (round robin: each policy's seed 0 in task 0, seed 1 in task
    1); `lfi report` over it reports every cell once, each group over both tasks' seeds."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("SDL_VIDEODRIVER", None)
    argv = [sys.executable, "-m", "services.cli", "sweep", "split", "--runs-dir", str(tmp_path), "--threads", "1"]
    argv += ["--grid", "policy=branched,subgoal", "--grid", "seed=0,1"]
    tiny = {
        **dict(spec.split("=") for spec in TINY),
        "iterations": "1",
        "bc-minutes": "0.1",
        "minutes_per_iteration": "0.1",
        "precision": "fp32",
        "bank-episodes": "0",
    }
    for spec in (f"{k}={v}" for k, v in tiny.items()):
        argv += ["--set", spec]
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.STDOUT, "text": True}
    tasks = [subprocess.Popen(argv, cwd=REPO, env={**env, "SLURM_ARRAY_TASK_ID": str(i), "SLURM_ARRAY_TASK_COUNT": "2"}, **pipes) for i in range(2)]
    outs = [task.communicate(timeout=240)[0] for task in tasks]
    for i, (task, out) in enumerate(zip(tasks, outs)):
        print(f"--- task {i}\n{out}", end="")
        assert task.returncode == 0, out
        assert f"2 of 4 cells (shard {i}/2)" in out and "2/2 cells done" in out
        assert f"branched-s{i}: finished in" in out and f"subgoal-s{i}: finished in" in out
    ran = [m for out in outs for m in re.findall(r"\| (\S+): finished in", out)]
    cells = ["branched-s0", "branched-s1", "subgoal-s0", "subgoal-s1"]
    assert sorted(ran) == cells, outs  # each cell ran once, in one of the two tasks

    lfi_report = [sys.executable, "-m", "services.cli", "report", "split", "--runs-dir", str(tmp_path)]
    report = subprocess.run(lfi_report, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stdout + report.stderr
    md = (tmp_path / "split" / "report" / "report.md").read_text()
    print(f"--- lfi report\n{report.stdout}--- report.md (its header and failures table)")
    print("\n".join(line for line in md.splitlines() if line.startswith(("4 cells", "| cell", "| branched-", "| subgoal-", "Trained on"))))
    assert "4 cells in 2 groups (2 seeds each)" in md
    rows = [line.split("|")[1].strip() for line in md.splitlines() if line.startswith("| ") and line.split("|")[1].strip() in cells]
    assert sorted(rows) == cells  # the failures table: a row per cell, each once
    assert "Trained on cpu in fp32, 1 torch thread (all 4 cells)." in md
    table = (tmp_path / "split" / "report" / "table.csv").read_text().splitlines()
    assert {line.split(",")[0] for line in table[1:]} == {"branched", "subgoal"}
    # every number over both tasks' seeds (the test bank's quantities have none: these cells skip the bank)
    counts = [(line.split(",")[2], line.split(",")[4]) for line in table[1:]]
    assert {n for q, n in counts if not q.startswith("bank")} == {"2"} and {n for q, n in counts if q.startswith("bank")} <= {"0"}


def test_a_cell_begun_before_a_setting_existed_resumes_at_its_default_only(tmp_path):
    # A cell.json written by code that had no learner.sample_weights (the setting came later, its default the old behaviour).
    cell = Cell("branched-s0", (("policy", "branched"), ("seed", "0")))
    settings = cell_settings("sw", str(tmp_path), cell, threads=1)
    prepare_cell(settings, cell)
    path = settings.run_dir / "cell.json"
    held = json.loads(path.read_text())
    del held["settings"]["learner"]["sample_weights"]
    path.write_text(json.dumps(held))
    assert prepare_cell(settings, cell) == "new"
    assert json.loads(path.read_text())["settings"]["learner"]["sample_weights"] == "uniform"  # written as it now is
    path.write_text(json.dumps(held))
    other = Cell("branched-s0", (("policy", "branched"), ("seed", "0"), ("learner.sample_weights", "iwr")))
    with pytest.raises(SettingsError, match=r"learner.sample_weights: None -> 'iwr'"):
        prepare_cell(cell_settings("sw", str(tmp_path), other, threads=1), other)
