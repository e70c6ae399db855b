"""`lfi learner`: the learner service on the bus (see services/learner/service.py); its
options are `LearnerServiceSettings`' (services/learner/settings.py). Also `lfi export`
and `lfi dataset check|repair` (services/learner/check.py), which read a run's store."""

from __future__ import annotations

import logging
from typing import Annotated

import typer

from common.help import HelpCommand
from common.options import settings_command
from services.learner.settings import DatasetCheckSettings, LearnerServiceSettings, resolves

RunArgument = Annotated[str, typer.Argument(help="Run name: its store is <runs-dir>/<run>/dataset and <runs-dir>/<run>/checkpoints.")]


@settings_command(LearnerServiceSettings, check=resolves)
def learner_command(
    settings: LearnerServiceSettings,
    resume: Annotated[bool, typer.Option(help="Continue the run in <runs-dir>/<run>.")] = False,
):
    """Ingest segments exactly once, run the iteration schedule, train, and publish weights."""
    from common import bus
    from common.logs import setup_logging
    from common.process import EXIT_GAVE_UP, stop_on_signals

    setup_logging("learner", "main")
    from common.durable import DiskFull
    from services.learner.checkpoints import CheckpointError
    from services.learner.dataset import DatasetError
    from services.learner.run import format_summary
    from services.learner.service import BarrierTimeout, LearnerService

    stop = stop_on_signals()
    with bus.open_session(settings.bus.options()) as session:
        try:
            service = LearnerService(session, settings, resume=resume)
        except (FileExistsError, DatasetError, CheckpointError) as e:  # what a person must look at before the run goes on
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from e
        except DiskFull as e:
            typer.echo(f"error: {e}: free some space and start the learner again with --resume", err=True)
            raise typer.Exit(1) from e
        service.stop = stop
        try:
            lines = service.run()
        except BarrierTimeout as e:
            logging.getLogger("lfi.learner").error("%s", e)
            raise typer.Exit(EXIT_GAVE_UP) from e
    typer.echo(format_summary(lines))


def export_command(
    run: Annotated[str, typer.Argument(help="Run name: its data set is runs/<run>/dataset.")],
    fmt: Annotated[
        str, typer.Option("--format", help="lerobot (a LeRobotDataset v3.0 directory) or parquet (steps.parquet and segments.parquet).")
    ] = "lerobot",
    out: Annotated[str | None, typer.Option(help="Where to write it (default: runs/<run>/export/<format>).")] = None,
    fps: Annotated[int | None, typer.Option(help="Frames per second to declare (default: measured from the steps' times).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an earlier export at the same place.")] = False,
    runs_dir: Annotated[str, typer.Option(help="Where runs are written.")] = "runs",
):
    """Export a run's data set for LeRobot or any Parquet reader; reads the store without changing it (a run may still be going)."""
    from pathlib import Path

    from common import keys
    from common.logs import setup_logging
    from services.learner.export import ExportError, export_run

    try:
        keys.validate_name(run, "run")  # the folder <runs-dir>/<run>
    except keys.KeyNameError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    setup_logging("export", run, level="ERROR")  # damaged records are reported below, once each
    run_dir = Path(runs_dir) / run
    target = Path(out) if out else run_dir / "export" / fmt
    try:
        report = export_run(run_dir, target, fmt, fps=fps, overwrite=overwrite)
    except ExportError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    for line in report.problems:
        typer.echo(f"error: {run_dir / 'dataset'}: {line}", err=True)
    typer.echo(
        f"{report.format}: {report.out}  {report.episodes} episodes (segments), {report.steps} steps "
        f"({report.labelled} labelled, {report.interventions} driven by the expert), {report.fps} fps, "
        f"{report.bytes_written() / 2**20:.1f} MiB"
    )
    if report.problems:
        typer.echo(f"error: {len(report.problems)} stretches of the store could not be read and are not in the export (above)", err=True)
        raise typer.Exit(1)


dataset_app = typer.Typer(help="A run's store: verify its records, index and checkpoints, or accept the loss of damaged records.", no_args_is_help=True)


def _run_dir(settings: DatasetCheckSettings, run: str):
    from pathlib import Path

    from common import keys

    try:
        return Path(settings.runs_dir) / keys.validate_name(run, "run")
    except keys.KeyNameError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e


@settings_command(DatasetCheckSettings, config=False)
def dataset_check_command(settings: DatasetCheckSettings, run: RunArgument):
    """Verify a run's store without changing it (a learner may be running): every record's checksum, the index, the
    checkpoints' digests and latest.pt. Names what is damaged; exit code 1 if anything is."""
    from common.logs import setup_logging
    from services.learner.check import check_run
    from services.learner.dataset import DatasetError

    run_dir = _run_dir(settings, run)
    setup_logging("dataset-check", run, level="ERROR")  # every finding is printed below, once
    try:
        report = check_run(run_dir)
    except DatasetError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    for line in report.notes:
        typer.echo(line)
    for line in report.damage:
        typer.echo(f"damaged: {line}", err=True)
    if report.damage:
        lost = f" ({len(report.lost)} acknowledged segments unreadable: {', '.join(report.lost)})" if report.lost else ""
        typer.echo(f"{run_dir}: {len(report.damage)} damaged{lost}; `lfi dataset repair {run}` accepts the data set's losses", err=True)
        raise typer.Exit(1)
    typer.echo(f"{run_dir}: no damage")


@settings_command(DatasetCheckSettings, config=False)
def dataset_repair_command(settings: DatasetCheckSettings, run: RunArgument):
    """Accept the loss of a run's damaged records, so that the learner starts without them: each is recorded as lost in the
    index (its bytes stay in place, and every later open reports it). Needs the learner stopped."""
    from common.logs import setup_logging
    from services.learner.check import repair_run
    from services.learner.dataset import DatasetError

    run_dir = _run_dir(settings, run)
    setup_logging("dataset-repair", run, level="ERROR")
    try:
        lost = repair_run(run_dir)
    except DatasetError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    for d in lost:
        typer.echo(f"recorded as lost: {d.describe().replace('unreadable', 'lost')}")
    typer.echo(f"{run_dir / 'dataset'}: {len(lost)} damaged stretches recorded as lost" if lost else f"{run_dir / 'dataset'}: nothing to repair")


dataset_app.command("check", cls=HelpCommand)(dataset_check_command)
dataset_app.command("repair", cls=HelpCommand)(dataset_repair_command)
