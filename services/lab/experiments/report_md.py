"""The sections of a sweep's report.md (see services/lab/experiments/report.py): each a list of
markdown lines, every number a mean over seeds with its 95 % Student-t interval."""

from __future__ import annotations

import math
import statistics

from services.lab.experiments.evaluate import CAUSE_NAMES, Driver
from services.lab.experiments.failure_context import failure_contexts
from services.lab.experiments.report import (
    FALSE_ALARM_RATE,
    INTERVAL,
    QUANTITIES,
    SWEPT_AXES,
    WARNING_HORIZON_S,
    Measure,
    Report,
    axis_summary,
    cell_steps,
    failures,
    fmt,
    frames_per_intervention_stats,
    has_axis,
)
from services.learner.run import torch_threads


def markdown(report: Report, figures: list[str]) -> str:
    """report.md's text: its sections, with the figures' file names (`figures`) shown where they fit."""
    return "\n".join(sections(report, figures)) + "\n"


def sections(report: Report, figures: list[str]) -> list[str]:
    out = header(report)
    out += accuracy(report)
    out += data_efficiency(report)
    out += failures_table(report)
    out += bank_section(report)
    for axis, name, _, title in SWEPT_AXES:
        if has_axis(report, axis):
            out += axis_table(report, axis, name, title)
    out += warning(report)
    out += cost(report)
    out += ["## Figures", ""] + [f"![{name}]({name})" for name in figures]
    return out


def header(report: Report) -> list[str]:
    measure = {
        Measure.SAFE: "a failure past the overseer ends a stretch like a takeover (autonomous / (takeovers + failures + 1))",
        Measure.PAPER: "only takeovers end a stretch (autonomous / (takeovers + 1)); failures past the overseer are free",
    }[report.measure]
    seeds = sorted({len(members) for members in report.groups.values()})
    return [
        f"# Sweep {report.sweep}",
        "",
        f"{len(report.cells)} cells in {len(report.groups)} groups ({', '.join(map(str, seeds))} seeds each). "
        f"Every number: {INTERVAL}; `(n=1)` where one seed gives no interval.",
        f"Time and distance without intervention: {measure}.",
        "",
    ]


def iteration_table(report: Report, quantity: str, digits: int = 1) -> list[str]:
    groups = report.series[quantity]
    n = max(len(v) for v in groups.values())
    head = "| group | " + " | ".join(f"iter {i}" for i in range(n)) + " |"
    rows = [head, "|---|" + "---|" * n]
    for g, intervals in groups.items():
        cells = [fmt(iv, digits) for iv in intervals] + ["–"] * (n - len(intervals))
        rows.append(f"| {g} | " + " | ".join(cells) + " |")
    return rows + [""]


def accuracy(report: Report) -> list[str]:
    return (
        ["## Accuracy", "", f"### {QUANTITIES['distance_m'][0]}", ""]
        + iteration_table(report, "distance_m")
        + [f"### {QUANTITIES['time_s'][0]}", ""]
        + iteration_table(report, "time_s")
    )


def data_efficiency(report: Report) -> list[str]:
    out = ["## Data efficiency", "", "### Labelled frames added per iteration", ""] + iteration_table(report, "frames_added", 0)
    out += ["### Takeovers per iteration", ""] + iteration_table(report, "takeovers", 1)
    out += ["### Expert frames added per iteration", "", "Labels the expert gave: the steps it drove, and DAgger's opinions at the policy's steps.", ""]
    out += iteration_table(report, "expert_frames", 0)
    trained = "Iteration 0's demonstrations, then every earlier drive's expert frames ([efficiency.png](efficiency.png): the bank distance against it)."
    out += ["### Expert frames each version was trained on", "", trained, ""]
    out += iteration_table(report, "expert_frames_trained", 0)
    out += [
        "### Frames per intervention",
        "",
        "Over every (seed, iteration) with a takeover; seconds at the cell's policy rate (the paper: 4 frames/s, means 17–25 frames).",
        "",
        "| group | n | mean, frames | variance | mean, s |",
        "|---|---|---|---|---|",
    ]
    for g, members in report.groups.items():
        n, mean, var = frames_per_intervention_stats(members)
        hz = members[0].policy_hz
        out.append(f"| {g} | {n} | {_f(mean)} | {_f(var)} | {_f(mean / hz, 2)} |")
    return out + [""]


def failures_table(report: Report) -> list[str]:
    n = max(len(c.lines) for c in report.cells)
    out = [
        "## Failures past the overseer",
        "",
        "Crashes + departures that ended an episode despite the overseer, per cell and iteration (the learned policy drove every iteration).",
        "",
        "| cell | " + " | ".join(f"iter {i}" for i in range(n)) + " | total |",
        "|---|" + "---|" * (n + 1),
    ]
    for cell in report.cells:
        counts = [failures(line) for line in cell.lines]
        out.append(f"| {cell.name} | " + " | ".join(map(str, counts + ["–"] * (n - len(counts)))) + f" | {sum(counts)} |")
    total = sum(failures(line) for c in report.cells for line in c.lines)
    out += ["", f"All cells: {total} failures past the overseer.", ""]
    contexts = [(cell.name, i, c) for cell in report.cells for i, steps in enumerate(cell_steps(cell)) for c in failure_contexts(steps)]
    if contexts:
        out += ["How each came about (services/lab/experiments/failure_context.py; the steps file of its drive):", ""]
        out += [f"- {name}, iteration {i}: {c.describe()}" for name, i, c in contexts] + [""]
    return out


PAIRED = "mean [95 % paired t interval: mean ± t(0.975, n−1)·s/√n over the n differences]"


def bank_section(report: Report) -> list[str]:
    """The test bank: each group's scores per iteration, the paired differences, and the reference drivers beside them."""
    bank = report.bank
    if bank is None:
        return ["## The test bank", "", "No cell scored its versions on the test bank (they ran with --bank-episodes 0).", ""]
    out = [
        "## The test bank",
        "",
        "Every version scored on the same seeded test episodes (services/lab/experiments/evaluate.py; never trained on), under its cell's overseer. "
        f"Differences: {PAIRED}.",
        "",
        f"### {QUANTITIES['bank_distance_m'][0]} (pooled over the bank)",
        "",
    ]
    out += iteration_table(report, "bank_distance_m")
    out += [f"### {QUANTITIES['bank_per_km'][0]} (pooled: takeovers / the policy's km)", ""] + iteration_table(report, "bank_per_km", 2)
    for quantity, digits in (("bank_lane_changes", 2), ("bank_steer_takeovers", 1), ("bank_brake_takeovers", 1), ("bank_failures", 1)):
        out += [f"### {QUANTITIES[quantity][0]}", ""] + iteration_table(report, quantity, digits)
    out += [
        "### Last iteration − iteration 0, paired over seeds",
        "",
        "| group | last iteration | distance w/o int., m | interventions per km |",
        "|---|---|---|---|",
    ]
    for g, (last, distance, per_km) in bank.progress.items():
        out.append(f"| {g} | {last} | {fmt(distance)} (n={distance.n}) | {fmt(per_km, 2)} (n={per_km.n}) |")
    out.append("")
    if bank.pairs:
        out += [
            "### Combination A − B, paired by seed (distance: by seed and bank episode)",
            "",
            "| A − B | iteration | distance w/o int., m | interventions per km |",
            "|---|---|---|---|",
        ]
        for a, b, at, distance, per_km in bank.pairs:
            out.append(f"| {a} − {b} | {at} | {fmt(distance)} (n={distance.n}) | {fmt(per_km, 2)} (n={per_km.n}) |")
        out.append("")
    out += reference_rows(bank.references)
    return out


def reference_rows(references: dict[str, dict[str, dict]]) -> list[str]:
    """The reference drivers on each bank the cells were scored on (pooled numbers)."""
    steer, brake = CAUSE_NAMES["departure"], CAUSE_NAMES["collision"]
    out = []
    for key, drivers in references.items():
        out += [
            f"### The reference drivers on bank {key}",
            "",
            "| driver | distance w/o int., m | time w/o int., s | interventions per km | takeovers / min | failures "
            f"| takeovers: {steer} | {brake} | lane changes done |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for driver in Driver:
            score = drivers.get(driver.value)
            if score is None:
                out.append(
                    f"| {driver} | not scored: `lfi experiment` keeps it in bank-references.json, `lfi evaluate --driver {driver}` prints it |" + " |" * 7
                )
                continue
            p = score["pooled"]
            causes, success = p["takeovers_by_cause"], p["lane_change_success"]
            out.append(
                f"| {driver} | {_f(p['distance_without_intervention'])} | {_f(p['time_without_intervention'])} | {_f(p['interventions_per_km'], 2)} | "
                f"{_f(p['takeovers_per_min'], 2)} | {p['failures']} | {causes.get('departure', 0)} | {causes.get('collision', 0)} | "
                f"{'–' if success is None else f'{100 * success:.0f} %'} |"
            )
        out.append("")
    return out


def axis_table(report: Report, axis: str, name: str, title: str) -> list[str]:
    out = [f"## {title}", ""]
    for quantity in ("distance_m", "time_s", "failures", "frames_added"):
        summary = axis_summary(report, axis, quantity)
        xs = sorted({x for points in summary.values() for x, _ in points})
        out += [f"### {QUANTITIES[quantity][0]}", "", "| group | " + " | ".join(f"{name} = {x:g}" for x in xs) + " |", "|---|" + "---|" * len(xs)]
        for g, points in summary.items():
            by_x = dict(points)
            out.append(f"| {g} | " + " | ".join(fmt(by_x[x]) if x in by_x else "–" for x in xs) + " |")
        out.append("")
    return out


def warning(report: Report) -> list[str]:
    if not report.warning:
        return []
    out = [
        "## The live sub-goal distance as an early warning",
        "",
        f"Score: ‖φ̂_k(s_(t−k)) − φ(s_t)‖ at each step the policy drove; positive: a takeover starts within the next {WARNING_HORIZON_S:g} s. "
        f"ROC AUC from ranks (0.5 = no warning), per cell over all its drives, then {INTERVAL}. "
        f"Lead time: from the start of the unbroken run of steps above the threshold that "
        f"{FALSE_ALARM_RATE:.0%} of the steps with no takeover ahead exceed, to the takeover "
        "(0 if the alarm was not up at the step before); median over takeovers.",
        "",
        "| group | ROC AUC | median lead, s | alarm up before | takeovers | positive steps / steps |",
        "|---|---|---|---|---|---|",
    ]
    for g, w in report.warning.items():
        out.append(
            f"| {g} | {fmt(w['auc'], 3)} | {_f(w['median_lead_s'], 2)} | {_f(100 * w['detected'], 0)} % | {w['takeovers']} | {w['positives']} / {w['steps']} |"
        )
    return out + [""]


def _f(x: float | None, digits: int = 1) -> str:
    return "–" if x is None or math.isnan(x) else f"{x:.{digits}f}"


def cost(report: Report) -> list[str]:
    """What the sweep cost on the machine that ran it: wall time, and the time and rate of training and driving."""
    lines = [line for c in report.cells for line in c.lines]
    train_s, drive_s = sum(line.get("train_s", 0.0) for line in lines), sum(line.get("drive_s", 0.0) for line in lines)
    rates = [line["samples_per_s"] for line in lines if line.get("samples_per_s")]
    first, last = sweep_span(report)
    out = [
        "## Cost",
        "",
        f"Wall time from the first cell's start to the last metrics line: {(last - first) / 60:.0f} min "
        f"({len(report.cells)} cells; cells side by side count once). Summed over cells: training {train_s / 60:.0f} min, "
        f"driving {drive_s / 60:.0f} min (each iteration's drive under the overseer; iteration 0's demonstrations are not in a line's timing).",
    ]
    if rates:
        median, low, high = statistics.median(rates), min(rates), max(rates)
        out.append(f"Training samples/s per round: median {median:.0f} (range {low:.0f}–{high:.0f}); torch threads per cell as in each cell.json.")
    return out + trained_on(report) + [""]


def trained_on(report: Report) -> list[str]:
    """What the cells trained on and in (their last metrics line's device, precision and
    threads), and a warning where shards that ran apart trained on different devices or
    in different precisions: their numbers then differ by more than the seeds."""
    kinds: dict[tuple[str, str, str], list[str]] = {}
    for cell in report.cells:
        last = cell.lines[-1]
        kind = (str(last["device"]), str(last["precision"]), str(last["threads"])) if "precision" in last else ("?", "?", "?")
        kinds.setdefault(kind, []).append(cell.name)

    def says(kind: tuple[str, str, str]) -> str:
        if kind[0] == "?":
            return "an unrecorded device and precision (metrics written before they were)"
        return f"{kind[0]} in {kind[1]}, {torch_threads(int(kind[2]))}"

    if len(kinds) == 1:
        ((kind, names),) = kinds.items()
        return [f"Trained on {says(kind)} (all {_cells(len(names))})."]
    out = ["Trained on:"] + [f"- {says(kind)}: {_cells(len(names))} ({', '.join(names)})" for kind, names in sorted(kinds.items())]
    if len({kind[:2] for kind in kinds}) > 1:
        out.append(
            "**The cells trained on different devices or in different precisions**: their numbers differ by more than the seeds "
            "(docs/reproducibility.md); rerun them with one `--set precision=...` (and device) to compare."
        )
    return out


def _cells(n: int) -> str:
    return f"{n} cell" if n == 1 else f"{n} cells"


def sweep_span(report: Report) -> tuple[float, float]:
    """(earliest config written, latest metrics line), as file times."""
    starts = [(c.run_dir / "config.toml").stat().st_mtime for c in report.cells if (c.run_dir / "config.toml").exists()]
    ends = [(c.run_dir / "metrics.jsonl").stat().st_mtime for c in report.cells]
    return min(starts or ends), max(ends)
