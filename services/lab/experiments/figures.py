"""The PNG figures of a sweep's report (see services/lab/experiments/report.py), drawn headless.

Lines are means over seeds and bands their 95 % Student-t intervals. `draw_all` draws
what the sweep has: the accuracy and data figures always, the last round's loss
curves where losses were logged, the k and delay sweeps where the grid has those axes,
and the sub-goal distance around takeovers where sub-goal cells recorded it.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: no display, the same pixels everywhere

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from services.lab.experiments.report import QUANTITIES, SWEPT_AXES, Report, axis_summary, cell_steps, has_axis, last_round_losses

DPI = 120


def draw_all(report: Report, out: Path) -> list[Path]:
    paths = [
        per_iteration_figure(report, ["distance_m", "time_s"], out / "accuracy.png", "Accuracy"),
        per_iteration_figure(report, ["frames_added", "failures"], out / "data.png", "Data efficiency and failures past the overseer"),
    ]
    for path in (losses_figure(report, out / "losses.png"), warning_figure(report, out / "warning.png"), efficiency_figure(report, out / "efficiency.png")):
        if path is not None:
            paths.append(path)
    for axis, name, title, _ in SWEPT_AXES:
        if has_axis(report, axis):
            paths.append(axis_figure(report, axis, name, title, out / f"{name}.png"))
    return paths


def _band(ax, xs, intervals, name: str) -> None:
    mean = np.array([iv.mean for iv in intervals])
    low, high = np.array([iv.low for iv in intervals]), np.array([iv.high for iv in intervals])
    (line,) = ax.plot(xs, mean, marker="o", label=name)
    ok = ~np.isnan(low)
    if ok.any():
        ax.fill_between(np.asarray(xs)[ok], low[ok], high[ok], color=line.get_color(), alpha=0.18)


def per_iteration_figure(report: Report, quantities: list[str], path: Path, title: str) -> Path:
    fig, axes = plt.subplots(1, len(quantities), figsize=(6 * len(quantities), 4.2), squeeze=False)
    for ax, quantity in zip(axes[0], quantities):
        for g, intervals in report.series[quantity].items():
            _band(ax, list(range(len(intervals))), intervals, g)
        ax.set_xlabel("iteration")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel(QUANTITIES[quantity][0])
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{title} ({report.sweep}; mean and 95 % t-interval over seeds; measure: {report.measure.value})", fontsize=10)
    return _save(fig, path)


def efficiency_figure(report: Report, path: Path) -> Path | None:
    """The bank distance of each version against the expert frames it was trained on (the paper's second figure); None without a bank."""
    if report.bank is None:
        return None
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for g, intervals in report.series["bank_distance_m"].items():
        xs = [iv.mean for iv in report.series["expert_frames_trained"][g][: len(intervals)]]
        _band(ax, xs, intervals, g)
    ax.set_xlabel(QUANTITIES["expert_frames_trained"][0])
    ax.set_ylabel(QUANTITIES["bank_distance_m"][0])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(f"Data efficiency ({report.sweep}; a point per version, mean and 95 % t-interval over seeds)", fontsize=10)
    return _save(fig, path)


def losses_figure(report: Report, path: Path) -> Path | None:
    curves = {g: c for g, members in report.groups.items() if (c := last_round_losses(members)) is not None}
    if not curves:
        return None
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for g, (version, steps, terms) in curves.items():
        ax.plot(steps, terms["loss"], label=f"{g} (v{version})")
    ax.set_xlabel("gradient step of the round")
    ax.set_ylabel("training loss (window mean, mean over seeds)")
    ax.set_title("The last training round's loss", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def axis_figure(report: Report, axis: str, name: str, xlabel: str, path: Path) -> Path:
    quantities = ["distance_m", "time_s", "failures"]
    fig, axes = plt.subplots(1, len(quantities), figsize=(5.5 * len(quantities), 4.2), squeeze=False)
    for ax, quantity in zip(axes[0], quantities):
        for g, points in axis_summary(report, axis, quantity).items():
            _band(ax, [x for x, _ in points], [iv for _, iv in points], g)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(f"{QUANTITIES[quantity][0]} (last iteration)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{name} sweep ({report.sweep}; mean and 95 % t-interval over seeds)", fontsize=10)
    return _save(fig, path)


def aligned_distance(report: Report, members, before_s: float = 3.0, after_s: float = 1.0):
    """Sub-goal distance around takeover starts, each cell's divided by its median over policy steps."""
    hz = members[0].policy_hz
    offsets = np.arange(-round(before_s * hz), round(after_s * hz) + 1)
    rows = []
    for cell in members:
        for d in cell_steps(cell):
            score = d["subgoal_distance"]
            if np.all(np.isnan(score)):
                continue
            policy_scores = score[(d["driver"] == 0) & ~np.isnan(score)]
            scale = float(np.median(policy_scores)) if policy_scores.size and np.median(policy_scores) > 0 else 1.0
            for j in np.flatnonzero(d["takeover_start"]):
                idx = j + offsets
                ok = (idx >= 0) & (idx < score.size)
                row = np.full(offsets.size, np.nan)
                row[ok] = np.where(d["episode"][idx[ok]] == d["episode"][j], score[idx[ok]] / scale, np.nan)
                rows.append(row)
    if not rows:
        return offsets / hz, None
    with warnings.catch_warnings():  # an offset no takeover reaches is NaN, and says so on the plot by a gap
        warnings.simplefilter("ignore", RuntimeWarning)
        return offsets / hz, np.nanmean(np.array(rows), axis=0)


def warning_figure(report: Report, path: Path) -> Path | None:
    if not report.warning:
        return None
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for g in report.warning:
        t, mean = aligned_distance(report, report.groups[g])
        if mean is not None:
            ax.plot(t, mean, marker=".", label=g)
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_xlabel("time from the takeover's start, s")
    ax.set_ylabel("sub-goal distance / the cell's median")
    ax.set_title("The live sub-goal distance around takeovers (mean over takeovers)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path
