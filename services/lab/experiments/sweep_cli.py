"""`lfi sweep` and `lfi report`: a grid of experiments and its statistics (services/lab/experiments/sweep.py
and report.py). Heavy modules are imported inside the commands, so `lfi --help` stays instant."""

from __future__ import annotations

import os
from enum import Enum
from typing import Annotated

import typer

NAMES_HELP = (
    "A name is an option of `lfi experiment` (scenario, lr, bc-steps, ...; see `lfi experiment --help`) "
    "or a setting's dotted key (learner.lr, overseer.delay.seconds, world.policy_hz; policy, collect, k, seed at the top); "
    "values are checked as the option's or the config file's are."
)


def sweep_command(
    name: Annotated[str, typer.Argument(help="Sweep name: its cells go to <runs-dir>/<name>/<cell>/.")],
    grid: Annotated[list[str] | None, typer.Option("--grid", help="An axis of the grid, name=v1,v2,... (repeat for more axes). " + NAMES_HELP)] = None,
    fixed: Annotated[list[str] | None, typer.Option("--set", help="A setting every cell shares, name=value (repeatable).")] = None,
    shard: Annotated[
        str | None,
        typer.Option(
            help="I/N: run only cells I, I+N, I+2N, ... of the grid (0-based), to split a sweep over machines; "
            "unset: a Slurm array task's (SLURM_ARRAY_TASK_ID of SLURM_ARRAY_TASK_COUNT), else 0/1."
        ),
    ] = None,
    jobs: Annotated[int, typer.Option(help="Cells run side by side, each in its own process.")] = 1,
    threads: Annotated[int | None, typer.Option(help="torch threads per cell (default: cores / jobs).")] = None,
    runs_dir: Annotated[str, typer.Option(help="Where runs are written.")] = "runs",
    list_cells: Annotated[bool, typer.Option("--list", help="Print this shard's cells and their state, run nothing.")] = False,
):
    """Run one experiment per cell of a grid of settings; run it again to skip finished cells and resume an interrupted one."""
    from common import keys
    from common.logs import setup_logging
    from common.process import stop_on_signals
    from common.settings import SettingsError
    from services.lab.experiments.sweep import (
        SweepRunner,
        cell_settings,
        cell_state,
        default_threads,
        grid_cells,
        parse_assignment,
        parse_axes,
        parse_shard,
        slurm_shard,
    )
    from services.lab.experiments.sweep import shard as take_shard

    setup_logging("sweep", name)
    try:
        keys.validate_name(name, "sweep")  # the folder <runs-dir>/<sweep>
        index, count = parse_shard(shard or slurm_shard(os.environ))
        cells = grid_cells(parse_axes(grid or []), [parse_assignment(spec) for spec in fixed or []])
        mine = take_shard(cells, index, count)
        per_cell = default_threads(jobs, threads)
    except (SettingsError, keys.KeyNameError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    if list_cells:
        for cell in mine:
            typer.echo(f"{cell.name}\t{cell_state(cell_settings(name, runs_dir, cell, per_cell))}")
        return
    typer.echo(f"sweep {name}: {len(mine)} of {len(cells)} cells (shard {index}/{count}), {jobs} at a time, torch threads {per_cell} each")
    runner = SweepRunner(name, runs_dir, mine, jobs, per_cell, say=lambda line: typer.echo(line), stop=stop_on_signals())
    try:
        failed = runner.run()
    except SettingsError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    except KeyboardInterrupt:
        typer.echo(f"sweep {name}: stopped; run the same command again to resume", err=True)
        raise typer.Exit(130) from None
    typer.echo(f"sweep {name}: {runner.finished}/{len(mine)} cells done" + (f", {failed} failed: {', '.join(runner.failed)}" if failed else ""))
    if failed:
        raise typer.Exit(1)


class MetricChoice(str, Enum):
    """Which time and distance without intervention `lfi report` plots (see services.lab.experiments.report.Measure)."""

    safe = "interventions-and-failures"
    paper = "interventions"


def report_command(
    sweep: Annotated[str, typer.Argument(help="The sweep's name (its cells are in <runs-dir>/<sweep>/).")],
    runs_dir: Annotated[str, typer.Option(help="Where runs are written.")] = "runs",
    out: Annotated[str | None, typer.Option(help="Where the report goes (default: <runs-dir>/<sweep>/report).")] = None,
    with_sweeps: Annotated[
        list[str] | None,
        typer.Option(
            "--with",
            help="Another sweep to report beside it (repeatable): groups are then named sweep/group, and cells of one seed and test bank pair across sweeps.",
        ),
    ] = None,
    metric: Annotated[
        MetricChoice,
        typer.Option(help="interventions-and-failures: a failure past the overseer ends a stretch (default); interventions: the paper's, failures free."),
    ] = MetricChoice.safe,
):
    """Tables (markdown, CSV) and PNG figures of a sweep: mean and 95 % Student-t interval over seeds per iteration."""
    from pathlib import Path

    from common import keys
    from services.lab.experiments.report import Measure, build_report, load_sweeps
    from services.lab.experiments.report_files import write_report

    sweep_dir = Path(runs_dir) / sweep
    try:
        names = [keys.validate_name(name, "sweep") for name in [sweep, *(with_sweeps or [])]]
        cells = load_sweeps([Path(runs_dir) / name for name in names])
    except (FileNotFoundError, keys.KeyNameError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    report = build_report(cells, Measure(metric.value), sweep)
    for path in write_report(report, Path(out) if out else sweep_dir / "report"):
        typer.echo(str(path))
