"""`lfi report`'s statistics on hand-made numbers: t intervals, ROC AUC, lead times, and a whole report of a hand-made sweep."""

import csv
import json
import math

import numpy as np
import pytest

from common.driving import DRIVER_EXPERT as E
from common.driving import DRIVER_POLICY as P
from common.metrics import RolloutMetrics
from services.lab.experiments.evaluate import episode_numbers, pooled
from services.lab.experiments.report import Measure, build_report, count_expert_frames, fmt, load_sweep, load_sweeps
from services.lab.experiments.report_files import write_report
from services.lab.experiments.report_md import markdown
from services.lab.experiments.stats import alarm_threshold, lead_times, mean_interval, mean_variance, paired_interval, roc_auc, t_quantile_975, warning_labels


def test_t_quantiles_from_the_table_and_beyond_it():
    assert t_quantile_975(1) == 12.7062 and t_quantile_975(2) == 4.3027 and t_quantile_975(30) == 2.0423
    # the expansion beyond the table, against the exact quantiles
    assert t_quantile_975(31) == pytest.approx(2.0395, abs=1e-4)
    assert t_quantile_975(60) == pytest.approx(2.0003, abs=1e-4)
    assert t_quantile_975(1000) == pytest.approx(1.9623, abs=1e-4)
    with pytest.raises(ValueError):
        t_quantile_975(0)


def test_mean_and_student_t_interval():
    iv = mean_interval([10.0, 12.0, 14.0])
    half = 4.3027 * 2.0 / math.sqrt(3)
    assert (iv.n, iv.mean, iv.sd) == (3, 12.0, 2.0)
    assert iv.low == pytest.approx(12.0 - half) and iv.high == pytest.approx(12.0 + half)
    two = mean_interval([1.0, 3.0])  # sd sqrt(2), t(1) = 12.7062
    assert two.high - two.mean == pytest.approx(12.7062 * math.sqrt(2) / math.sqrt(2))
    one = mean_interval([5.0, math.nan])
    assert one.n == 1 and one.mean == 5.0 and math.isnan(one.low)
    assert mean_interval([]).n == 0
    assert mean_variance([20.0, 22.0, 24.0, math.nan]) == (3, 22.0, 4.0)


def test_roc_auc_from_ranks():
    assert roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1], bool)) == 0.75
    assert roc_auc(np.array([1.0, 2.0, 3.0]), np.array([0, 1, 1], bool)) == 1.0
    assert roc_auc(np.array([3.0, 2.0, 1.0]), np.array([0, 1, 1], bool)) == 0.0
    # a tie between a positive and a negative counts half: (0.5 + 0 + 1 + 1) / 4
    assert roc_auc(np.array([1.0, 1.0, 2.0, 3.0]), np.array([0, 1, 0, 1], bool)) == 0.625
    assert roc_auc(np.array([np.nan, 1.0, 2.0]), np.array([1, 0, 1], bool)) == 1.0  # no score, not counted
    assert math.isnan(roc_auc(np.array([1.0, 2.0]), np.array([1, 1], bool)))


def _steps(drivers, scores, dt=0.25, episode=None):
    n = len(drivers)
    episode = np.zeros(n, np.int64) if episode is None else np.asarray(episode, np.int64)
    step = np.zeros(n, np.int64)
    for i in range(1, n):
        step[i] = 0 if episode[i] != episode[i - 1] else step[i - 1] + 1
    drivers = np.asarray(drivers, np.uint8)
    start = (drivers == E) & np.concatenate([[True], (drivers[:-1] != E) | (episode[1:] != episode[:-1])])
    return {
        "episode": episode,
        "step": step,
        "sim_time": step * dt,
        "driver": drivers,
        "takeover_start": start,
        "failure": np.zeros(n, bool),
        "subgoal_distance": np.asarray(scores, np.float64),
    }


def test_warning_labels_and_lead_times_on_hand_made_steps():
    #            0    1    2    3    4    5    6    7    8    9
    drivers = [P, P, P, P, P, P, E, E, P, P]
    scores = [np.nan, 1.0, 1.0, 1.0, 5.0, 6.0, 7.0, 1.0, 1.0, 1.0]
    d = _steps(drivers, scores)  # 0.25 s per step: the takeover starts at step 6, t = 1.5 s
    candidates, labels = warning_labels(d, horizon_s=1.0)
    assert candidates.tolist() == [False] + [True] * 5 + [False, False, True, True]
    assert np.flatnonzero(labels).tolist() == [2, 3, 4, 5]  # t in [0.5, 1.5): within 1 s before the takeover
    # positives score 1, 1, 5, 6 against negatives 1, 1, 1: ties count half
    assert roc_auc(d["subgoal_distance"][candidates], labels[candidates]) == pytest.approx((1.5 + 1.5 + 3 + 3) / 12)
    lt = lead_times(d, threshold=2.0)
    assert lt.leads.tolist() == [0.5] and lt.median == 0.5 and lt.detected == 1.0  # above from step 4 (1.0 s) to 1.5 s
    assert lead_times(d, threshold=5.5).leads.tolist() == [0.25]
    assert lead_times(d, threshold=9.0).leads.tolist() == [0.0] and lead_times(d, threshold=9.0).detected == 0.0
    # the threshold exceeded by 5 % of the negatives (steps 1, 8, 9: all 1.0)
    assert alarm_threshold(d["subgoal_distance"][candidates], labels[candidates]) == 1.0
    # a takeover right at an episode's start has no policy step to warn from
    d2 = _steps([P, P, E, E], [1.0, 2.0, 3.0, 4.0], episode=[0, 0, 1, 1])
    assert lead_times(d2, threshold=0.0).leads.tolist() == []


def _line(i, autonomous_distance, takeovers=0, departures=0, frames_added=10, autonomous_time=None):
    return {
        "iteration": i,
        "policy_version": i,
        "autonomous_distance": autonomous_distance,
        "autonomous_time": autonomous_distance / 10.0 if autonomous_time is None else autonomous_time,
        "takeovers": takeovers,
        "crashes": 0,
        "departures": departures,
        "frames_added": frames_added,
    }


def _cell(sweep_dir, name, values, lines, hz=4.0):
    run = sweep_dir / name
    run.mkdir(parents=True)
    axes = list(values)
    cell = {
        "name": name,
        "axes": axes,
        "assignments": [[a, v] for a, v in values.items()],
        "threads": 1,
        "settings": {"backend": "highway", "world": {"policy_hz": hz}},
    }
    (run / "cell.json").write_text(json.dumps(cell))
    (run / "metrics.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    return run


@pytest.fixture
def sweep(tmp_path):
    d = tmp_path / "hand"
    # subgoal-lbb: iteration 0 distances 100, 120, 140; seed 2's 140 m came with a departure
    _cell(d, "subgoal-lbb-s0", {"policy": "subgoal", "collect": "lbb", "seed": "0"}, [_line(0, 100.0, frames_added=40, takeovers=2), _line(1, 300.0)])
    _cell(d, "subgoal-lbb-s1", {"policy": "subgoal", "collect": "lbb", "seed": "1"}, [_line(0, 120.0, frames_added=44, takeovers=2), _line(1, 310.0)])
    _cell(
        d,
        "subgoal-lbb-s2",
        {"policy": "subgoal", "collect": "lbb", "seed": "2"},
        [_line(0, 140.0, departures=1, frames_added=48, takeovers=2), _line(1, 320.0)],
    )
    # branched-col: two seeds, one of them stopped after iteration 0
    _cell(d, "branched-col-s0", {"policy": "branched", "collect": "col", "seed": "0"}, [_line(0, 50.0, takeovers=1), _line(1, 70.0, takeovers=1)])
    _cell(d, "branched-col-s1", {"policy": "branched", "collect": "col", "seed": "1"}, [_line(0, 30.0, takeovers=1)])
    return d


def test_a_hand_made_sweep_reports_known_means_and_intervals(sweep):
    paper = build_report(load_sweep(sweep), Measure.PAPER, "hand")
    assert set(paper.groups) == {"subgoal-lbb", "branched-col"}
    iv = paper.series["distance_m"]["subgoal-lbb"][1]
    assert (iv.n, iv.mean, iv.sd) == (3, 310.0, 10.0)
    assert iv.high - iv.mean == pytest.approx(4.3027 * 10.0 / math.sqrt(3))
    # iteration 0: 2 takeovers each, so 100/3, 120/3, 140/3 under the paper's measure ...
    i0 = paper.series["distance_m"]["subgoal-lbb"][0]
    assert i0.mean == pytest.approx(40.0) and i0.sd == pytest.approx(20.0 / 3)
    # ... and seed 2's departure ends one more stretch under the safe-learning one
    safe = build_report(load_sweep(sweep), Measure.SAFE, "hand")
    s0 = safe.series["distance_m"]["subgoal-lbb"][0]
    assert s0.mean == pytest.approx((100 / 3 + 120 / 3 + 140 / 4) / 3)
    assert paper.series["distance_m"]["subgoal-lbb"][0].mean == pytest.approx((100 / 3 + 120 / 3 + 140 / 3) / 3)
    b = paper.series["distance_m"]["branched-col"]
    assert (b[0].n, b[0].mean) == (2, 20.0) and (b[1].n, b[1].mean) == (1, 35.0) and math.isnan(b[1].low)
    assert paper.series["failures"]["subgoal-lbb"][0].mean == pytest.approx(1 / 3)


def test_the_report_files(sweep, tmp_path):
    report = build_report(load_sweep(sweep), Measure.PAPER, "hand")
    paths = write_report(report, tmp_path / "out")
    names = {p.name for p in paths}
    assert {"report.md", "table.csv", "accuracy.png", "data.png"} <= names
    for p in paths:
        if p.suffix == ".png":
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    with open(tmp_path / "out" / "table.csv") as f:
        rows = list(csv.DictReader(f))
    row = next(r for r in rows if r["group"] == "subgoal-lbb" and r["iteration"] == "1" and r["quantity"] == "distance_m")
    half = 4.3027 * 10.0 / math.sqrt(3)
    assert (row["n"], float(row["mean"]), float(row["sd"])) == ("3", 310.0, 10.0)
    assert float(row["ci95_low"]) == pytest.approx(310.0 - half, abs=1e-3) and float(row["ci95_high"]) == pytest.approx(310.0 + half, abs=1e-3)
    md = (tmp_path / "out" / "report.md").read_text()
    assert "Student-t" in md
    half_20 = 4.3027 * 20 / 3 / math.sqrt(3)
    assert f"| subgoal-lbb | 40.0 [{40 - half_20:.1f}, {40 + half_20:.1f}] | 310.0 [{310 - half:.1f}, {310 + half:.1f}] |" in md
    # frames per intervention: 40/2, 44/2, 48/2 over the iterations with a takeover; 4 frames/s
    assert "| subgoal-lbb | 3 | 22.0 | 4.0 | 5.50 |" in md
    assert "| subgoal-lbb-s2 | 1 | 0 | 1 |" in md and "All cells: 1 failures past the overseer." in md


def test_how_a_failure_came_about_from_hand_made_steps():
    from services.lab.experiments.failure_context import failure_contexts

    # episode 0: the expert hands back at step 3, danger flagged from step 6, the policy departs at step 8
    # (0.2 s steps, 0.6 s margin left, then -0.1 m: outside); episode 1 ends in time
    n = 14
    steps = {
        "episode": np.array([0] * 9 + [1] * 5),
        "sim_time": np.concatenate([np.arange(9) * 0.2, np.arange(5) * 0.2]),
        "driver": np.array([E, E, E, E, P, P, P, P, P, P, P, P, P, P]),
        "failure": np.array([False] * 8 + [True] + [False] * 5),
        "danger": np.array([False] * 6 + [True, True, False] + [False] * 5),
        "lateral_offset": np.full(n, 1.9),
        "corridor_lo": np.full(n, -2.0),
        "corridor_hi": np.full(n, 2.0),
    }
    (c,) = failure_contexts(steps)
    assert (c.episode, c.expert_drove) == (0, False)
    assert c.sim_time == pytest.approx(1.6) and c.since_danger_s == pytest.approx(0.4) and c.since_handback_s == pytest.approx(1.0)
    assert c.corridor_margin_m == pytest.approx(0.1)
    assert c.describe() == "episode 0 at 1.6 s: the policy drove; danger flagged 0.4 s before, 1.0 s after a handback, +0.10 m inside the corridor"
    # a file from before the diagnostic columns: what the basic columns allow
    basic = {k: v for k, v in steps.items() if k not in ("danger", "lateral_offset", "corridor_lo", "corridor_hi")}
    (old,) = failure_contexts(basic)
    assert old.since_danger_s is None and math.isnan(old.corridor_margin_m) and "not recorded" in old.describe()


def test_the_cost_section_sums_the_cells_timings(tmp_path):
    from services.lab.experiments.report_md import cost

    d = tmp_path / "timed"
    for seed, rate in ((0, 900.0), (1, 1100.0), (2, 1300.0)):
        lines = [dict(_line(i, 100.0), train_s=60.0, drive_s=30.0, samples_per_s=rate + i) for i in range(2)]
        _cell(d, f"s{seed}", {"seed": str(seed)}, lines)
    text = "\n".join(cost(build_report(load_sweep(d), sweep="timed")))
    # 3 cells x 2 lines: 6 min of training, 3 of driving; the rates 900, 901, 1100, 1101, 1300, 1301
    assert "training 6 min, driving 3 min" in text
    assert "median 1100 (range 900–1301)" in text
    assert "Trained on an unrecorded device and precision" in text  # lines written before they said


def test_the_cost_section_says_what_the_cells_trained_on_and_warns_when_shards_differ(tmp_path):
    from services.lab.experiments.report_md import cost

    def cell(d, seed, device, precision, threads):
        _cell(d, f"s{seed}", {"seed": str(seed)}, [dict(_line(0, 100.0), device=device, precision=precision, threads=threads, seed=seed)])

    def text(d):
        return "\n".join(cost(build_report(load_sweep(d), sweep=d.name)))

    one = tmp_path / "one"
    cell(one, 0, "cpu", "fp32", 2)
    cell(one, 1, "cpu", "fp32", 2)
    assert "Trained on cpu in fp32, 2 torch threads (all 2 cells)." in text(one)
    merged = tmp_path / "merged"  # shards that ran apart: other thread counts, one node with bf16 (auto)
    cell(merged, 0, "cpu", "fp32", 2)
    cell(merged, 1, "cpu", "fp32", 2)
    cell(merged, 2, "cpu", "fp32", 4)
    assert "- cpu in fp32, 2 torch threads: 2 cells (s0, s1)" in text(merged) and "- cpu in fp32, 4 torch threads: 1 cell (s2)" in text(merged)
    assert "different precisions" not in text(merged)  # threads move only the last bits
    cell(merged, 3, "cpu", "bf16", 2)
    assert "- cpu in bf16, 2 torch threads: 1 cell (s3)" in text(merged) and "different devices or in different precisions" in text(merged)


def test_the_action_fit_of_known_predictions():
    import torch

    from services.lab.experiments.action_fit import fit_terms

    # labels: steer 0.2, -0.2, 0.2, -0.2 (variance 0.04), brake on one step in four
    label = torch.tensor([[0.2, 1.0], [-0.2, 0.0], [0.2, 0.0], [-0.2, 0.0]])
    perfect = fit_terms(label, label[:, 0].clone(), torch.tensor([5.0, -5.0, -5.0, -5.0]))
    assert perfect["steer_r2"] == pytest.approx(1.0) and perfect["brake_accuracy"] == 1.0 and perfect["brake_rate"] == 0.25
    assert perfect["brake_base_bce"] == pytest.approx(-(0.25 * math.log(0.25) + 0.75 * math.log(0.75)))
    # steering straight ahead whatever the frame explains none of the variance; a constant logit at the
    # base rate scores the base rate's cross-entropy
    blind = fit_terms(label, torch.zeros(4), torch.full((4,), math.log(0.25 / 0.75)))
    assert blind["steer_r2"] == pytest.approx(0.0, abs=1e-6) and blind["steer_mse"] == pytest.approx(0.04)
    assert blind["brake_bce"] == pytest.approx(blind["brake_base_bce"], abs=1e-6)


def test_paired_intervals_on_hand_made_pairs():
    iv = paired_interval([12.0, 15.0, 20.0], [10.0, 12.0, 14.0])  # differences 2, 3, 6: mean 11/3
    diffs = [2.0, 3.0, 6.0]
    sd = math.sqrt(sum((d - 11 / 3) ** 2 for d in diffs) / 2)
    assert (iv.n, iv.mean) == (3, pytest.approx(11 / 3)) and iv.sd == pytest.approx(sd)
    assert iv.high - iv.mean == pytest.approx(4.3027 * sd / math.sqrt(3))
    assert paired_interval([1.0, None, 3.0], [0.0, 5.0, math.nan]).n == 1  # a pair missing a value is left out
    with pytest.raises(ValueError):
        paired_interval([1.0], [1.0, 2.0])


def _banked(line, distances, takeovers, key="bank1"):
    """A line with a two-episode bank score: the policy's metres and the takeovers per episode, no failure."""
    return line | {
        "bank_key": key, "bank_episodes": len(distances), "bank_autonomous_distance": sum(distances), "bank_takeovers": sum(takeovers),
        "bank_failures": 0, "bank_takeovers_by_cause": {"departure": 0, "collision": sum(takeovers)}, "bank_lane_change_success": 0.5,
        "bank_episode_autonomous_distance": distances, "bank_episode_takeovers": takeovers,
        "bank_episode_failures": [0] * len(distances), "bank_episode_distance_without_intervention": [d / (t + 1) for d, t in zip(distances, takeovers)],
    }  # fmt: skip


def test_the_test_bank_section_pairs_versions_and_combinations_beside_the_reference_drivers(tmp_path):
    d = tmp_path / "bank"
    a = {"s0": ([100.0, 200.0], [1, 1], [300.0, 300.0], [0, 1]), "s1": ([100.0, 100.0], [0, 1], [200.0, 200.0], [1, 1])}
    for seed, (d0, t0, d1, t1) in a.items():
        lines = [_banked(_line(0, 10.0), d0, t0), _banked(_line(1, 10.0), d1, t1)]
        _cell(d, f"subgoal-lbb-{seed}", {"policy": "subgoal", "seed": seed[1]}, lines)
    for seed, d1 in {"s0": [100.0, 100.0], "s1": [150.0, 50.0]}.items():
        _cell(d, f"branched-lbb-{seed}", {"policy": "branched", "seed": seed[1]}, [_banked(_line(0, 10.0), d1, [0, 0]), _banked(_line(1, 10.0), d1, [0, 0])])
    constant = pooled([episode_numbers(1, RolloutMetrics(autonomous_distance=900.0, autonomous_time=60.0, takeovers=2), "time_limit", {"collision": 2}, None)])
    (d / "bank-references.json").write_text(json.dumps({"bank1": {"drivers": {"constant": {"pooled": constant}}}}))
    report = build_report(load_sweep(d), Measure.PAPER, "bank")
    bank = report.bank
    # iteration 1 − iteration 0 per seed, pooled over the bank: s0 600/2 − 300/3 = 200, s1 400/3 − 200/2 = 100/3
    last, distance, per_km = bank.progress["subgoal"]
    assert last == 1 and distance.n == 2 and distance.mean == pytest.approx((200 + 100 / 3) / 2)
    assert distance.sd == pytest.approx((200 - 100 / 3) / math.sqrt(2))
    assert per_km.mean == pytest.approx(((1 / 0.6 - 2 / 0.3) + (2 / 0.4 - 1 / 0.2)) / 2)
    # branched − subgoal (the groups in name order) at iteration 1, per seed and episode: (100 − 300, 100 − 150, 150 − 100, 50 − 100)
    ((ga, gb, at, by_episode, by_seed),) = bank.pairs
    expected = mean_interval([-200.0, -50.0, 50.0, -50.0])
    assert (ga, gb, at) == ("branched", "subgoal", 1)
    assert by_episode.n == 4 and by_episode.mean == pytest.approx(expected.mean) and by_episode.sd == pytest.approx(expected.sd)
    assert by_episode.high - by_episode.mean == pytest.approx(3.1824 * expected.sd / 2)
    assert by_seed.n == 2 and by_seed.mean == pytest.approx(-(1 / 0.6 + 2 / 0.4) / 2)
    md = markdown(report, [])
    assert "## The test bank" in md and "### The reference drivers on bank bank1" in md
    assert "| constant | 300.0 | 20.0 | 2.22 | 2.00 | 0 | 0 | 2 | – |" in md  # 900 m / 3 stretches, 2 per 0.9 km, 2 per minute
    assert "| expert-brake | not scored" in md and "| expert | not scored" in md
    assert "| subgoal | 0.50 [0.50, 0.50] | 0.50 [0.50, 0.50] |" in md  # lane changes completed
    assert "| subgoal | 1.5 [-4.9, 7.9] | 1.5 [-4.9, 7.9] |" in md  # brake-caused takeovers: 2 and 1 at iteration 0, 1 and 2 at 1
    assert f"| subgoal | 1 | {fmt(distance)} (n=2) |" in md and f"| branched − subgoal | 1 | {fmt(by_episode)} (n=4) |" in md


def test_two_sweeps_pair_across_each_other_on_the_same_bank_only(tmp_path):
    # Sweep "old": lbb, seeds 0 and 1. Sweep "new": lbb again (another setting, same grid), seed 0
    # on the same bank and seed 1 on another one: only seed 0 may pair.
    for sweep, finals in {"old": ([300.0, 100.0], [200.0, 200.0]), "new": ([400.0, 300.0], [900.0, 900.0])}.items():
        for seed, final in enumerate(finals):
            key = "bank2" if (sweep, seed) == ("new", 1) else "bank1"
            lines = [_banked(_line(0, 10.0), [100.0, 100.0], [0, 0], key), _banked(_line(1, 10.0), final, [0, 0], key)]
            _cell(tmp_path / sweep, f"lbb-s{seed}", {"collect": "lbb", "seed": str(seed)}, lines)
    report = build_report(load_sweeps([tmp_path / "old", tmp_path / "new"]), Measure.PAPER, "old")
    assert sorted(report.groups) == ["new/lbb", "old/lbb"]
    ((a, b, at, by_episode, by_seed),) = report.bank.pairs
    assert (a, b, at) == ("old/lbb", "new/lbb", 1)
    # seed 0 only, per episode: 300 − 400, 100 − 300
    assert by_episode.n == 2 and by_episode.mean == pytest.approx(-150.0) and by_seed.n == 1
    assert load_sweeps([tmp_path / "old"])[0].group() == "lbb"  # one sweep: names as before


def test_expert_frames_are_counted_where_a_run_did_not_record_them():
    lines = [{"dataset_frames": 950, "frames_added": 50, "takeover_steps": 20}, {"frames_added": 60, "takeover_steps": 30}, {"expert_frames": 7}]
    count_expert_frames(lines, "lbb")
    assert [x["expert_frames"] for x in lines] == [20, 30, 7]
    assert [x["expert_frames_trained"] for x in lines] == [900, 920, 950]  # the 900 demonstrations, then each drive's
    dagger = [{"dataset_frames": 1350, "frames_added": 450, "takeover_steps": 20}, {"frames_added": 450, "takeover_steps": 0}]
    count_expert_frames(dagger, "dagger")
    assert [x["expert_frames_trained"] for x in dagger] == [900, 1350]
