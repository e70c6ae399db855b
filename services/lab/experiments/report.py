"""`lfi report SWEEP`: a sweep's results as tables and figures, with intervals over seeds.

Reads every cell of ``runs/<sweep>/`` (its cell.json, metrics.jsonl, steps/ and
losses/), groups the cells by their axes other than the seed, and writes to
``runs/<sweep>/report/`` (or `out`):

- ``report.md``: the tables (accuracy, data efficiency, failures past the overseer per
  cell and iteration, the k and delay sweeps where the grid has those axes, the
  sub-goal distance as an early warning), each number a mean over seeds with its 95 %
  Student-t interval (`services.lab.experiments.stats`);
- the test bank, where the cells scored their versions on it (`services.lab.experiments.evaluate`):
  paired differences with 95 % intervals, the last iteration − iteration 0 over seeds, and
  combination A − B per seed and bank episode (distance) and per seed (interventions per
  km), beside the reference drivers' scores on the same bank (``bank-references.json``);
- ``table.csv``: every (group, iteration, quantity) with n, mean, interval and sd;
- PNG figures (`services.lab.experiments.figures`): accuracy.png, data.png, losses.png, and k.png,
  delay.png, warning.png where they apply.

The accuracy measure is the safe-learning one by default (a failure past the overseer
ends a stretch, `common.metrics`); ``--metric interventions`` gives the paper's, where
failures are free. Both are computed here from each line's raw counts, so runs written
before the safe-learning fields existed report the same way::

    report = build_report(load_sweep(Path("runs/main")), Measure.SAFE)
    write_report(report, Path("runs/main/report"))  # services/lab/experiments/report_files.py

This module reads and groups; what writes the report imports it, never the other way:
report_md.py (the markdown), figures.py (the PNGs) and report_files.py (the files).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np

from services.lab.experiments.evaluate import read_references
from services.lab.experiments.names import DELAY, SEED, key, label
from services.lab.experiments.recording import load_steps, read_losses
from services.lab.experiments.stats import Interval, alarm_threshold, lead_times, mean_interval, mean_variance, paired_interval, roc_auc, warning_labels
from services.lab.experiments.sweep import CELL_FILE
from services.learner.run import read_metrics

WARNING_HORIZON_S = 1.0
"""The early warning's question: does a takeover start within this many seconds?"""
FALSE_ALARM_RATE = 0.05
"""The alarm threshold for lead times: exceeded by this fraction of the steps with no takeover ahead."""
INTERVAL = "mean [95 % Student-t interval over seeds: mean ± t(0.975, n−1)·s/√n]"


class Measure(str, Enum):
    """Which time and distance without intervention the report plots."""

    SAFE = "interventions-and-failures"
    """A failure past the overseer ends a stretch too (the default)."""
    PAPER = "interventions"
    """Only takeovers end a stretch; failures are free."""


@dataclass
class CellData:
    """One cell of a sweep as the report needs it."""

    name: str
    run_dir: Path
    axes: list[str]
    values: dict[str, str]
    """Each axis's value in this cell, as given on the command line."""
    lines: list[dict]
    policy_hz: float
    sweep: str = ""
    """Set where a report joins several sweeps: the group names then begin with it (``l3y/lbb``)."""

    def group(self) -> str:
        """The cell's name without its seed: cells that differ only in the seed form a group."""
        parts = [label(a, self.values[a]) for a in self.axes if a != SEED]
        name = "-".join(parts) or "all"
        return f"{self.sweep}/{name}" if self.sweep else name

    def value(self, axis: str) -> str | None:
        return self.values.get(axis)


def load_sweeps(sweep_dirs: list[Path]) -> list[CellData]:
    """`load_sweep` of each; with more than one, every group is named after its sweep (cells of one bank pair across them)."""
    if len(sweep_dirs) == 1:
        return load_sweep(sweep_dirs[0])
    return [dataclasses.replace(c, sweep=d.name) for d in sweep_dirs for c in load_sweep(d)]


def load_sweep(sweep_dir: Path) -> list[CellData]:
    """Every cell of the sweep with at least one iteration's metrics, in name order."""
    cells = []
    for cell_file in sorted(sweep_dir.glob(f"*/{CELL_FILE}")):
        run_dir = cell_file.parent
        cell = json.loads(cell_file.read_text())
        lines = read_metrics(run_dir / "metrics.jsonl")
        if not lines:
            continue
        values = {key(name): value for name, value in cell["assignments"]}
        axes = [key(name) for name in cell.get("axes", [])]  # by dotted key (an older cell.json: as given)
        hz = cell["settings"]["world"]["policy_hz"] if cell["settings"]["backend"] == "highway" else 5.0
        count_expert_frames(lines, cell["settings"].get("collect"))
        cells.append(CellData(cell["name"], run_dir, axes, {a: values[a] for a in axes}, lines, float(hz)))
    if not cells:
        raise FileNotFoundError(f"{sweep_dir}: no cell with metrics (is it a sweep's folder? `lfi sweep` writes runs/<sweep>/<cell>/)")
    return cells


def count_expert_frames(lines: list[dict], collect: str | None) -> None:
    """Give each line `expert_frames` (the labels its drive took from the expert) where the run did not record it,
    and `expert_frames_trained` (those the version was trained on: iteration 0's demonstrations, then every earlier
    drive's). Before the experiment counted them: the takeover steps, or in dagger and lfd every frame kept."""
    if not lines:
        return
    total = lines[0].get("dataset_frames", 0) - lines[0].get("frames_added", 0)  # the demonstrations
    for line in lines:
        if "expert_frames" not in line:
            line["expert_frames"] = line.get("frames_added", 0) if collect in ("dagger", "lfd") else line.get("takeover_steps", 0)
        line["expert_frames_trained"] = total
        total += line["expert_frames"]


# -- what one line says --------------------------------------------------------------


def failures(line: dict) -> int:
    return int(line["crashes"]) + int(line["departures"])


def stretches(line: dict, measure: Measure) -> int:
    return int(line["takeovers"]) + 1 + (failures(line) if measure is Measure.SAFE else 0)


def distance(line: dict, measure: Measure) -> float:
    return line["autonomous_distance"] / stretches(line, measure)


def time_without(line: dict, measure: Measure) -> float:
    return line["autonomous_time"] / stretches(line, measure)


def frames_per_intervention(line: dict) -> float:
    return line["frames_added"] / line["takeovers"] if line["takeovers"] else math.nan


def bank_distance(line: dict, measure: Measure) -> float:
    """The version's distance without intervention pooled over the test bank (NaN for a line without one)."""
    if "bank_episodes" not in line:
        return math.nan
    stretches = line["bank_takeovers"] + 1 + (line["bank_failures"] if measure is Measure.SAFE else 0)
    return line["bank_autonomous_distance"] / stretches


def bank_per_km(line: dict, _measure: Measure | None = None) -> float:
    """Interventions per km pooled over the test bank: takeovers over the policy's kilometres (NaN without a bank or a metre)."""
    if "bank_episodes" not in line or not line["bank_autonomous_distance"] > 0:
        return math.nan
    return line["bank_takeovers"] / (line["bank_autonomous_distance"] / 1000.0)


def bank_value(name: str):
    """A quantity of a line's bank score by its ``bank_`` name (NaN for a line without one, or without the value)."""

    def value(line: dict, _measure: Measure) -> float:
        x = line.get(f"bank_{name}")
        return math.nan if x is None else float(x)

    return value


def bank_cause(cause: str):
    """The takeovers on the bank that p_c's `cause` started (NaN for a line without a bank)."""
    return lambda line, _m: float(line["bank_takeovers_by_cause"].get(cause, 0)) if "bank_episodes" in line else math.nan


def bank_episode_distances(line: dict, measure: Measure) -> list[float]:
    """Per test episode, the distance without intervention (the measure's), in the bank's order."""
    failed = line["bank_episode_failures"] if measure is Measure.SAFE else [0] * len(line["bank_episode_takeovers"])
    return [d / (t + 1 + f) for d, t, f in zip(line["bank_episode_autonomous_distance"], line["bank_episode_takeovers"], failed)]


QUANTITIES = {
    "distance_m": ("distance without intervention, m", distance),
    "time_s": ("time without intervention, s", time_without),
    "frames_added": ("labelled frames added", lambda line, _m: float(line["frames_added"])),
    "takeovers": ("takeovers", lambda line, _m: float(line["takeovers"])),
    "failures": ("failures past the overseer", lambda line, _m: float(failures(line))),
    "frames_per_intervention": ("frames per intervention", lambda line, _m: frames_per_intervention(line)),
    "expert_frames": ("expert frames added (labels the expert gave: its driving, DAgger's opinions)", lambda line, _m: float(line["expert_frames"])),
    "expert_frames_trained": ("expert frames the version was trained on (demonstrations included)", lambda line, _m: float(line["expert_frames_trained"])),
    "bank_distance_m": ("distance without intervention on the test bank, m", bank_distance),
    "bank_per_km": ("interventions per km on the test bank", bank_per_km),
    "bank_steer_takeovers": ("takeovers on the test bank for the steering (p_c's departure)", bank_cause("departure")),
    "bank_brake_takeovers": ("takeovers on the test bank for a gap (p_c's collision)", bank_cause("collision")),
    "bank_lane_changes": ("lane-change commands completed on the test bank, fraction of those decided", bank_value("lane_change_success")),
    "bank_failures": ("failures past the overseer on the test bank", bank_value("failures")),
}


# -- the report ----------------------------------------------------------------------


@dataclass
class Report:
    sweep: str
    measure: Measure
    cells: list[CellData]
    groups: dict[str, list[CellData]]
    series: dict[str, dict[str, list[Interval]]] = field(default_factory=dict)
    """quantity -> group -> interval per iteration."""
    warning: dict[str, dict] = field(default_factory=dict)
    """group -> early-warning summary (sub-goal groups only)."""
    bank: BankComparison | None = None
    """The paired comparisons on the test bank; None where no cell scored a version on one."""


@dataclass
class BankComparison:
    """Paired differences on the test bank (`bank_comparison`)."""

    progress: dict[str, tuple[int, Interval, Interval]]
    """group -> (last iteration L, L − 0 of the pooled bank distance, of interventions per km), paired over seeds."""
    pairs: list[tuple[str, str, int, Interval, Interval]]
    """(A, B, iteration, A − B of the distance per seed and bank episode, of interventions per km per seed)."""
    references: dict[str, dict[str, dict]]
    """bank key -> reference driver -> its score (`services.lab.experiments.evaluate.score_bank`), {} where none is kept."""


def group_cells(cells: list[CellData]) -> dict[str, list[CellData]]:
    groups: dict[str, list[CellData]] = {}
    for cell in cells:
        groups.setdefault(cell.group(), []).append(cell)
    return groups


def per_iteration(cells: list[CellData], fn, measure: Measure) -> list[Interval]:
    """fn(line) over the cells' seeds, for each iteration any of them reached."""
    n = max(len(c.lines) for c in cells)
    return [mean_interval([fn(c.lines[i], measure) for c in cells if i < len(c.lines)]) for i in range(n)]


def build_report(cells: list[CellData], measure: Measure = Measure.SAFE, sweep: str = "") -> Report:
    report = Report(sweep, measure, cells, group_cells(cells))
    for quantity, (_, fn) in QUANTITIES.items():
        report.series[quantity] = {g: per_iteration(members, fn, measure) for g, members in report.groups.items()}
    report.bank = bank_comparison(report.groups, measure)
    for g, members in report.groups.items():
        summary = warning_summary(members)
        if summary is not None:
            report.warning[g] = summary
    return report


def banked(cell: CellData) -> int:
    """How many of the cell's first iterations were scored on the test bank iteration 0 was scored on."""
    n, key = 0, cell.lines[0].get("bank_key")
    while n < len(cell.lines) and key is not None and cell.lines[n].get("bank_key") == key:
        n += 1
    return n


def bank_comparison(groups: dict[str, list[CellData]], measure: Measure) -> BankComparison | None:
    """Each group's last iteration − iteration 0 over its seeds, each pair of groups A − B (cells paired by
    seed, at the last iteration both reached: per seed and bank episode for the distance), and the reference
    drivers' scores kept in the sweep folder; None where no cell was scored on a bank."""
    scored = {g: [c for c in members if banked(c)] for g, members in groups.items()}
    scored = {g: members for g, members in scored.items() if members}
    if not scored:
        return None
    progress = {}
    for g, members in scored.items():
        last = min(banked(c) for c in members) - 1
        first, final = [c.lines[0] for c in members], [c.lines[last] for c in members]
        progress[g] = (
            last,
            paired_interval([bank_distance(x, measure) for x in final], [bank_distance(x, measure) for x in first]),
            paired_interval([bank_per_km(x) for x in final], [bank_per_km(x) for x in first]),
        )
    names = list(scored)
    pairs = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            seeds_b = {c.value(SEED): c for c in scored[b]}
            matched = [(ca, seeds_b[ca.value(SEED)]) for ca in scored[a] if ca.value(SEED) in seeds_b]
            if not matched:
                continue
            at = min(min(banked(ca), banked(cb)) for ca, cb in matched) - 1
            matched = [(ca, cb) for ca, cb in matched if same_bank(ca.lines[at], cb.lines[at])]
            if not matched:
                continue
            la, lb = [ca.lines[at] for ca, _ in matched], [cb.lines[at] for _, cb in matched]
            da = [d for line in la for d in bank_episode_distances(line, measure)]
            db = [d for line in lb for d in bank_episode_distances(line, measure)]
            pairs.append((a, b, at, paired_interval(da, db), paired_interval([bank_per_km(x) for x in la], [bank_per_km(x) for x in lb])))
    references: dict[str, dict[str, dict]] = {}
    for members in scored.values():
        for c in members:
            key = c.lines[0]["bank_key"]
            if key not in references:
                references[key] = read_references(c.run_dir.parent).get(key, {}).get("drivers", {})
    return BankComparison(progress, pairs, references)


def same_bank(a: dict, b: dict) -> bool:
    """Two versions scored on the same test episodes: the same bank (its key) and as many of them."""
    return a.get("bank_key") == b.get("bank_key") and a["bank_episodes"] == b["bank_episodes"]


def cell_steps(cell: CellData) -> list[dict[str, np.ndarray]]:
    return [load_steps(p) for p in sorted(cell.run_dir.glob("steps/iter-*.npz"), key=lambda p: int(p.stem.split("-")[1]))]


def cell_warning(cell: CellData) -> dict | None:
    """AUC, lead times and how many takeovers, over all of a cell's drives; None without sub-goal distances."""
    drives = [d for d in cell_steps(cell) if not np.all(np.isnan(d["subgoal_distance"]))]
    if not drives:
        return None
    score_parts, label_parts = [], []
    for d in drives:
        candidates, lab = warning_labels(d, WARNING_HORIZON_S)
        score_parts.append(d["subgoal_distance"][candidates])
        label_parts.append(lab[candidates])
    scores, labels = np.concatenate(score_parts), np.concatenate(label_parts)
    threshold = alarm_threshold(scores, labels, FALSE_ALARM_RATE)
    leads = np.concatenate([lead_times(d, threshold).leads for d in drives])
    return {"auc": roc_auc(scores, labels), "leads": leads, "positives": int(labels.sum()), "steps": int(labels.size)}


def warning_summary(cells: list[CellData]) -> dict | None:
    per_cell = [w for w in (cell_warning(c) for c in cells) if w is not None]
    if not per_cell:
        return None
    leads = np.concatenate([w["leads"] for w in per_cell])
    return {
        "auc": mean_interval([w["auc"] for w in per_cell]),
        "median_lead_s": float(np.median(leads)) if leads.size else math.nan,
        "detected": float(np.mean(leads > 0)) if leads.size else math.nan,
        "takeovers": int(leads.size),
        "positives": sum(w["positives"] for w in per_cell),
        "steps": sum(w["steps"] for w in per_cell),
    }


def frames_per_intervention_stats(cells: list[CellData]) -> tuple[int, float, float]:
    """(n, mean, variance) of frames per intervention over every (seed, iteration) with a takeover."""
    return mean_variance([frames_per_intervention(line) for c in cells for line in c.lines])


def last_round_losses(cells: list[CellData]) -> tuple[int, list[int], dict[str, np.ndarray]] | None:
    """(version, steps, term -> mean over seeds per logged step) of the latest round every cell has."""
    rounds = [sorted(int(p.stem[1:]) for p in c.run_dir.glob("losses/v*.jsonl")) for c in cells]
    if not all(rounds):
        return None
    version = min(r[-1] for r in rounds)
    curves = [read_losses(c.run_dir / "losses" / f"v{version}.jsonl") for c in cells]
    n = min(len(c) for c in curves)
    if n == 0:
        return None
    terms = [k for k in curves[0][0] if k not in ("step", "steps_averaged")]
    mean = {t: np.mean([[line[t] for line in c[:n]] for c in curves], axis=0) for t in terms}
    return version, [line["step"] for line in curves[0][:n]], mean


def axis_summary(report: Report, axis: str, quantity: str) -> dict[str, list[tuple[float, Interval]]]:
    """quantity at each cell's last iteration against `axis`: group-without-axis -> [(axis value, interval)]."""
    out: dict[str, dict[float, list[float]]] = {}
    fn = QUANTITIES[quantity][1]
    for cell in report.cells:
        if cell.value(axis) is None:
            continue
        rest = "-".join(label(a, cell.values[a]) for a in cell.axes if a not in (SEED, axis)) or "all"
        x = float(cell.values[axis])
        out.setdefault(rest, {}).setdefault(x, []).append(fn(cell.lines[-1], report.measure))
    return {g: [(x, mean_interval(v)) for x, v in sorted(points.items())] for g, points in sorted(out.items())}


SWEPT_AXES = (
    ("k", "k", "sub-goal horizon k, steps", "k sweep: the last iteration against the sub-goal horizon k (steps)"),
    (DELAY, "delay", "overseer reaction delay, s", "Delay sweep: the last iteration against the overseer's reaction delay (s)"),
)
"""The axes with a figure and a table of their own: (dotted key, short name, axis label, section title)."""


def has_axis(report: Report, axis: str) -> bool:
    return any(axis in c.axes for c in report.cells)


# -- formatting ---------------------------------------------------------------------------


def fmt(iv: Interval, digits: int = 1) -> str:
    if iv.n == 0:
        return "–"
    if iv.n == 1:
        return f"{iv.mean:.{digits}f} (n=1)"
    return f"{iv.mean:.{digits}f} [{iv.low:.{digits}f}, {iv.high:.{digits}f}]"
