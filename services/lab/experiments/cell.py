"""One cell of a sweep in a process of its own: ``python -m services.lab.experiments.cell runs/<sweep>/<cell>``.

`lfi sweep` starts it; it reads the cell's ``cell.json`` (written by the sweep), builds
the experiment's settings from it and runs, or resumes, the experiment there. It logs
to stderr, which the sweep appends to ``experiment.log`` in the cell's folder.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path


def run_cell(cell_dir: Path) -> int:
    from common.logs import setup_logging
    from services.lab.experiments.experiment import run_experiment
    from services.lab.experiments.names import experiment_settings
    from services.lab.experiments.sweep import CELL_FILE

    cell = json.loads((cell_dir / CELL_FILE).read_text())
    settings = experiment_settings([tuple(a) for a in cell["assignments"]])
    sweep_dir = cell_dir.resolve().parent
    settings = dataclasses.replace(settings, run=cell_dir.name, runs_dir=str(sweep_dir))
    settings = dataclasses.replace(settings, learner=dataclasses.replace(settings.learner, threads=int(cell["threads"])))
    setup_logging("experiment", cell["name"])
    run_experiment(settings, resume=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m services.lab.experiments.cell runs/<sweep>/<cell>")
    sys.exit(run_cell(Path(sys.argv[1])))
