"""`lfi learner`: the learner service on the bus (see services/learner/service.py); its
options are `LearnerServiceSettings`' (services/learner/settings.py)."""

from __future__ import annotations

import logging
from typing import Annotated

import typer

from common.options import settings_command
from services.learner.settings import LearnerServiceSettings, resolves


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
    from services.learner.run import format_summary
    from services.learner.service import BarrierTimeout, LearnerService

    stop = stop_on_signals()
    with bus.open_session(settings.bus.options()) as session:
        try:
            service = LearnerService(session, settings, resume=resume)
        except FileExistsError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from e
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

    from common.logs import setup_logging
    from services.learner.export import ExportError, export_run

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
