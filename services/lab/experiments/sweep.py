"""`lfi sweep`: one experiment per cell of a grid of settings, resumable, shardable, parallel.

A sweep is named, and its grid is given as axes (``--grid policy=branched,subgoal``,
``--grid seed=0,1,2``) over any experiment setting, by its `lfi experiment` option name
or its dotted key (`services.lab.experiments.names`), with fixed settings beside it
(``--set scenario=highway``). Each cell of the product is one `lfi experiment` run in
``runs/<sweep>/<cell>/``, named by its axes' labels (``subgoal-lbb-s0``: policy and
collection first, the seed last). A cell's ``cell.json`` holds what it was asked to
be, each setting by its dotted key; the cell runs in its own process (``python -m
services.lab.experiments.cell``), so `--jobs N` runs N side by side, each with cores / N torch
threads. Run the same command again and finished cells (every iteration in
metrics.jsonl) are skipped, and an interrupted one continues through the experiment's
own resume, which repeats an interrupted drive or training round exactly.
`--shard I/N` keeps cells I, I + N, I + 2N, ... of the grid (0-based), so N machines or
a Slurm array split one sweep::

    lfi sweep main --grid policy=branched,subgoal --grid collect=demo,col,lbb --grid seed=0,1,2 \\
        --set scenario=highway --shard $SLURM_ARRAY_TASK_ID/3 --jobs 2

Without `--shard`, a task of a Slurm job array (``sbatch --array=0-2``) takes its shard
from ``SLURM_ARRAY_TASK_ID`` and ``SLURM_ARRAY_TASK_COUNT`` (`slurm_shard`).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from common import keys
from common.settings import SettingsError, to_tree
from services.lab.experiments.experiment import check_simulated
from services.lab.experiments.names import SEED, experiment_settings, key, label, setting_at
from services.learner.run import read_metrics
from services.learner.settings import ExperimentSettings

log = logging.getLogger(__name__)

CELL_FILE = "cell.json"
NOT_SETTABLE = {"run": "runs/<sweep>/<cell>", "runs_dir": "--runs-dir", "learner.threads": "--threads"}
"""What the sweep itself sets for each cell (and how to change it)."""
NAME_FIRST = ("policy", "collect")
NAME_LAST = (SEED,)


@dataclass(frozen=True)
class Cell:
    """One experiment of a sweep: its name and the (key, value) settings that make it."""

    name: str
    assignments: tuple[tuple[str, str], ...]
    """The fixed settings, then this cell's value on each axis, by dotted key."""
    axes: tuple[str, ...] = ()
    """The dotted keys of the grid's axes, in the order of the name's labels."""


def parse_assignment(spec: str) -> tuple[str, str]:
    """``name=value`` as (dotted key, value)."""
    name, sep, value = spec.partition("=")
    if not sep or not name.strip() or not value.strip():
        raise SettingsError(f"expected name=value, got {spec!r}")
    return key(name), value.strip()


def parse_axes(grid: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``name=v1,v2,...`` specs as (dotted key, values), in the order given."""
    axes = []
    for spec in grid:
        name, values = parse_assignment(spec)
        axes.append((name, [v.strip() for v in values.split(",") if v.strip()]))
    return axes


def grid_cells(axes: Sequence[tuple[str, Sequence[str]]], fixed: Sequence[tuple[str, str]] = ()) -> list[Cell]:
    """Every cell of the grid, in a fixed order (the product of the axes in the order given).

    Axes and fixed settings are (name, ...) pairs; a cell holds each by its dotted key."""
    axes = [(key(name), list(values)) for name, values in axes]
    fixed = [(key(name), value) for name, value in fixed]
    paths = [k for k, _ in axes] + [k for k, _ in fixed]
    for path in set(paths):
        if paths.count(path) > 1:
            raise SettingsError(f"{path} is given more than once (as an axis or a fixed setting)")
        if path in NOT_SETTABLE:
            raise SettingsError(f"{path} is set by the sweep ({NOT_SETTABLE[path]})")
    for name, values in axes:
        if not values:
            raise SettingsError(f"axis {name} has no values")
        if len(set(values)) != len(values):
            raise SettingsError(f"axis {name} repeats a value: {','.join(values)}")
    order = sorted(range(len(axes)), key=lambda i: _name_rank(axes[i][0], i))
    cells = []
    for combo in itertools.product(*(values for _, values in axes)):
        parts = [label(axes[i][0], combo[i]) for i in order]
        assignments = tuple(fixed) + tuple((name, value) for (name, _), value in zip(axes, combo))
        cells.append(Cell("-".join(parts) if parts else "default", assignments, tuple(axes[i][0] for i in order)))
    names = [c.name for c in cells]
    if len(set(names)) != len(names):
        raise SettingsError("two cells would get the same name; give the axes values that differ in their labels")
    for cell in cells:
        check_cell(cell)  # every cell must make valid settings before any runs
    return cells


def check_cell(cell: Cell) -> None:
    """SettingsError unless the cell's settings make an experiment this process can drive,
    and each setting it gives is one the experiment keeps (not one it derives from others)."""
    settings = experiment_settings(cell.assignments)
    try:
        resolved = settings.resolved()
        check_simulated(resolved)
    except ValueError as e:
        raise SettingsError(f"cell {cell.name}: {e}") from None
    for k, text in cell.assignments:
        given, kept = setting_at(settings, k), setting_at(resolved, k)
        if given is not None and given != kept:
            raise SettingsError(f"{k}={text}: the experiment derives {k} from its other settings (it would run with {kept!r}); set those instead")


def _name_rank(k: str, position: int) -> tuple[int, int]:
    if k in NAME_FIRST:
        return (0, NAME_FIRST.index(k))
    if k in NAME_LAST:
        return (2, position)
    return (1, position)


def parse_shard(spec: str) -> tuple[int, int]:
    """``I/N`` (0 <= I < N) as (I, N)."""
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise SettingsError(f"--shard takes I/N with whole numbers, e.g. 0/4; got {spec!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise SettingsError(f"--shard {spec}: need 0 <= I < N")
    return i, n


def slurm_shard(env: Mapping[str, str]) -> str:
    """The shard of a Slurm job array's task, ``I/N``: its task id counted from the array's
    first (``SLURM_ARRAY_TASK_ID - SLURM_ARRAY_TASK_MIN``) of ``SLURM_ARRAY_TASK_COUNT``
    tasks; ``0/1`` (the whole grid) outside an array."""
    if "SLURM_ARRAY_TASK_ID" not in env or "SLURM_ARRAY_TASK_COUNT" not in env:
        return "0/1"
    first = int(env.get("SLURM_ARRAY_TASK_MIN", "0"))
    return f"{int(env['SLURM_ARRAY_TASK_ID']) - first}/{int(env['SLURM_ARRAY_TASK_COUNT'])}"


def shard(cells: Sequence[Cell], index: int, count: int) -> list[Cell]:
    """This shard's cells: every count-th of the grid from `index` (round robin, so shards stay balanced)."""
    return [cell for j, cell in enumerate(cells) if j % count == index]


def cell_settings(sweep: str, runs_dir: str, cell: Cell, threads: int) -> ExperimentSettings:
    s = experiment_settings(cell.assignments)
    # The cell is a run of its own in the sweep's folder: <runs-dir>/<sweep>/<cell>.
    s = dataclasses.replace(s, run=cell.name, runs_dir=str(Path(runs_dir) / keys.validate_name(sweep, "sweep")))
    return dataclasses.replace(s, learner=dataclasses.replace(s.learner, threads=threads))


def identity(settings: ExperimentSettings) -> dict:
    """What makes a cell this cell: its resolved settings, less the thread count, the checkpoints kept, where it is,
    how many iterations it runs (a finished cell given more iterations continues, as a resumed run does) and the test
    bank its versions are scored on (it changes no training: a cell begun before the bank, or with another, resumes)."""
    d = json.loads(json.dumps(to_tree(settings.resolved())))  # as cell.json holds it (tuples as lists)
    d["learner"].pop("threads")
    d["learner"].pop("checkpoints_kept", None)  # what is kept on disk, not what is computed
    d.pop("bank", None)
    d.pop("iterations")
    for name in ("run", "runs_dir"):
        d.pop(name)
    return d


def cell_state(settings: ExperimentSettings) -> str:
    """ "finished" (every iteration in metrics.jsonl), "started" or "new"."""
    run_dir = settings.run_dir
    lines = read_metrics(run_dir / "metrics.jsonl")
    if len(lines) >= settings.iterations:
        return "finished"
    return "started" if (run_dir / "checkpoints").exists() or lines else "new"


def prepare_cell(settings: ExperimentSettings, cell: Cell) -> str:
    """Write or check the cell's cell.json; returns its state. A cell that exists with other
    settings is an error: the grid or the fixed settings changed under the same sweep name."""
    path = settings.run_dir / CELL_FILE
    wanted = {
        "name": cell.name,
        "axes": list(cell.axes),
        "assignments": [list(a) for a in cell.assignments],
        "threads": settings.learner.threads,
        "settings": identity(settings),
    }
    if path.exists():
        held = json.loads(path.read_text())
        diff = sorted(_differences(held["settings"], wanted["settings"], identity(ExperimentSettings())))
        if diff:
            raise SettingsError(f"{settings.run_dir} holds a cell with other settings ({', '.join(diff)}); use another sweep name or the old settings")
        if held["threads"] != settings.learner.threads and cell_state(settings) == "started":
            log.warning(
                "%s was started with %d torch threads and resumes with %d: its numbers may differ in the last bits",
                cell.name,
                held["threads"],
                settings.learner.threads,
            )
    settings.run_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(wanted, indent=2) + "\n")
    os.replace(tmp, path)
    return cell_state(settings)


_MISSING = object()


def _differences(held, wanted, default, prefix: str = "") -> list[str]:
    """Where two cells' settings differ. A setting the held cell.json lacks was added to the code since, and every
    setting added keeps the earlier behaviour at its default: absent there and at its default here is no difference."""
    if isinstance(held, dict) and isinstance(wanted, dict):
        default = default if isinstance(default, dict) else {}
        keys = held.keys() | wanted.keys()
        return [d for k in keys for d in _differences(held.get(k, _MISSING), wanted.get(k, _MISSING), default.get(k, _MISSING), f"{prefix}{k}.")]
    if held is _MISSING and wanted == default:
        return []
    return [] if held == wanted else [f"{prefix[:-1]}: {None if held is _MISSING else held!r} -> {None if wanted is _MISSING else wanted!r}"]


def default_threads(jobs: int, threads: int | None) -> int:
    """torch threads per cell so that jobs x threads <= cores."""
    cores = len(os.sched_getaffinity(0))
    if jobs < 1:
        raise SettingsError("--jobs must be >= 1")
    if threads is None:
        return max(1, cores // jobs)
    if threads < 1 or jobs * threads > cores:
        raise SettingsError(f"{jobs} jobs x {threads} threads is more than the {cores} cores here")
    return threads


@dataclass
class _Running:
    cell: Cell
    settings: ExperimentSettings
    process: subprocess.Popen
    started: float
    done: int
    """Iterations in its metrics.jsonl when last looked at."""
    since: float
    """When `done` last grew (or the cell started)."""


class SweepRunner:
    """Runs a list of cells, `jobs` at a time, and says what happens, one line per event."""

    def __init__(self, sweep: str, runs_dir: str, cells: Sequence[Cell], jobs: int, threads: int, say: Callable[[str], None], stop=None, poll_s: float = 0.5):
        self.sweep, self.runs_dir, self.jobs, self.threads, self.say, self.stop, self.poll_s = sweep, runs_dir, jobs, threads, say, stop, poll_s
        self.cells = list(cells)
        self.total = len(self.cells)
        self.finished = 0
        self.failed: list[str] = []
        self._iteration_s: list[float] = []
        self._left: dict[str, int] = {}
        """Iterations still to run, per cell not finished."""

    def run(self) -> int:
        """Run every cell not finished; returns the number that failed."""
        queue = []
        for cell in self.cells:
            settings = cell_settings(self.sweep, self.runs_dir, cell, self.threads)
            state = prepare_cell(settings, cell)
            if state == "finished":
                self.finished += 1
                self.say(f"{self._prefix()} | {cell.name}: finished before, skipped")
                continue
            self._left[cell.name] = settings.iterations - len(read_metrics(settings.run_dir / "metrics.jsonl"))
            queue.append((cell, settings, state))
        running: list[_Running] = []
        try:
            while queue or running:
                while queue and len(running) < self.jobs and not self._stopping():
                    running.append(self._start(*queue.pop(0)))
                if self._stopping():
                    raise KeyboardInterrupt
                time.sleep(self.poll_s)
                running = [r for r in running if not self._look(r)]
        finally:
            for r in running:
                r.process.terminate()
            for r in running:
                r.process.wait()
        return len(self.failed)

    def _stopping(self) -> bool:
        return self.stop is not None and self.stop.is_set()

    def _start(self, cell: Cell, settings: ExperimentSettings, state: str) -> _Running:
        run_dir = settings.run_dir
        with open(run_dir / "experiment.log", "ab") as out:
            process = subprocess.Popen([sys.executable, "-m", "services.lab.experiments.cell", str(run_dir)], stdout=out, stderr=subprocess.STDOUT)
        done = len(read_metrics(run_dir / "metrics.jsonl"))
        how = f"resumed at iteration {done}" if state == "started" else "started"
        self.say(f"{self._prefix()} | {cell.name}: {how} ({settings.iterations} iterations, torch threads {self.threads}, pid {process.pid})")
        now = time.monotonic()
        return _Running(cell, settings, process, now, done, now)

    def _look(self, r: _Running) -> bool:
        """Report what changed in a running cell; True once it has ended."""
        code = r.process.poll()  # before reading the metrics, so the last line of a cell that ended is seen
        done = len(read_metrics(r.settings.run_dir / "metrics.jsonl"))
        now = time.monotonic()
        if done > r.done:
            self._iteration_s.append((now - r.since) / (done - r.done))
            self._left[r.cell.name] = r.settings.iterations - done
            self.say(f"{self._prefix()} | {r.cell.name}: iteration {done - 1} done ({done}/{r.settings.iterations}, {self._iteration_s[-1]:.0f} s)")
            r.done, r.since = done, now
        if code is None:
            return False
        self._left.pop(r.cell.name, None)
        if code == 0 and done >= r.settings.iterations:
            self.finished += 1
            self.say(f"{self._prefix()} | {r.cell.name}: finished in {now - r.started:.0f} s")
        else:
            self.failed.append(r.cell.name)
            self.say(f"{self._prefix()} | {r.cell.name}: FAILED (exit {code}); see {r.settings.run_dir / 'experiment.log'}")
        return True

    def _prefix(self) -> str:
        return f"sweep {self.sweep}: {self.finished}/{self.total} cells done, ETA {self._eta()}"

    def _eta(self) -> str:
        left = sum(self._left.values())
        if left == 0:
            return "0 s"
        if not self._iteration_s:
            return "unknown"
        seconds = left * (sum(self._iteration_s) / len(self._iteration_s)) / max(1, min(self.jobs, len(self._left)))
        return format_duration(seconds)


def format_duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h} h {m:02d} min" if h else f"{m} min {s:02d} s" if m else f"{s} s"
