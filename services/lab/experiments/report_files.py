"""The files of `lfi report` (see services/lab/experiments/report.py): report.md (its
sections: report_md.py), table.csv and the PNG figures (figures.py), written together::

    paths = write_report(build_report(load_sweep(Path("runs/main"))), Path("runs/main/report"))
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from services.lab.experiments import figures
from services.lab.experiments.report import Report
from services.lab.experiments.report_md import markdown


def write_report(report: Report, out: Path) -> list[Path]:
    """report.md, table.csv and the figures; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    written = [write_csv(report, out / "table.csv")]
    written += figures.draw_all(report, out)
    md = out / "report.md"
    md.write_text(markdown(report, [p.name for p in written if p.suffix == ".png"]))
    return [md, *written]


def write_csv(report: Report, path: Path) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["group", "iteration", "quantity", "measure", "n", "mean", "ci95_low", "ci95_high", "sd", "interval"])
        for quantity, groups in report.series.items():
            for g, intervals in groups.items():
                for i, iv in enumerate(intervals):
                    w.writerow(
                        [g, i, quantity, report.measure.value, iv.n, _num(iv.mean), _num(iv.low), _num(iv.high), _num(iv.sd), "student-t 95% over seeds"]
                    )
    return path


def _num(x: float) -> str:
    return "" if x is None or math.isnan(x) else f"{x:.6g}"
