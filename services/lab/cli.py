"""`lfi experiment` (the paper's protocol in one process, services/lab/experiment.py; its
options are `ExperimentSettings`', services/learner/settings.py) and `lfi rollout` (the
data side without learning, services/lab/rollout.py): the commands that drive the actor,
the overseer and the learner together in one process."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from common.options import settings_command
from services.lab.rollout import RolloutSweep, rollout
from services.learner.settings import ExperimentSettings, resolves


def runnable(settings: ExperimentSettings, chosen: frozenset[str]) -> None:
    """Refuse, before anything is created, settings that do not resolve, a device that is not
    here, or what one process cannot drive (the real truck)."""
    from services.lab.experiment import check_simulated

    resolves(settings, chosen)
    check_simulated(settings.resolved())


@settings_command(ExperimentSettings, check=runnable)
def experiment_command(
    settings: ExperimentSettings,
    resume: Annotated[bool, typer.Option(help="Continue a stopped run of the same name.")] = False,
):
    """Run the paper's protocol in one process: BC at iteration 0, then drive under the delayed overseer, collect, retrain."""
    from common.durable import DiskFull
    from common.logs import setup_logging
    from services.lab.experiment import run_experiment
    from services.learner.checkpoints import CheckpointError
    from services.learner.dataset import DatasetError
    from services.learner.run import format_summary

    s = settings.resolved()
    s.run_dir.mkdir(parents=True, exist_ok=True)
    setup_logging("experiment", str(s.run), path=str(s.run_dir / "experiment.log"))
    try:
        lines = run_experiment(s, resume=resume)
    except (FileExistsError, DatasetError, CheckpointError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    except DiskFull as e:
        typer.echo(f"error: {e}: free some space and run it again with --resume", err=True)
        raise typer.Exit(1) from e
    typer.echo(format_summary(lines))
    typer.echo(f"results: {s.run_dir}/metrics.jsonl")


@settings_command(RolloutSweep)
def rollout_command(
    settings: RolloutSweep, as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object per delay instead of a table.")] = False
):
    """Drive a deliberately poor policy under the delayed overseer; print takeovers, failures and frames kept per mode."""
    import logging

    from common.logs import setup_logging

    setup_logging("rollout")
    log = logging.getLogger("lfi.rollout")
    r = settings.rollout
    world = r.world.scenario if r.backend == "highway" else f"the truck ({r.truck_scenario})"
    rows = []
    for d, one in settings.each():
        log.info("driving %.1f simulated minutes of %s on %s with a %.2f s reaction delay", r.minutes, r.policy, world, d)
        result = rollout(one).to_dict()
        result["delay_s"] = d
        rows.append(result)
        if as_json:
            typer.echo(json.dumps(result))
    if not as_json:
        typer.echo(format_rollout_table(rows, r.world.scenario if r.backend == "highway" else f"truck-sim {r.truck_scenario}", r.policy))


def format_rollout_table(rows: list[dict], scenario: str, policy: str) -> str:
    head = f"{scenario}, {policy} driver\n"
    cols = ["delay s", "takeovers", "expert steps", "time w/o int. s", "dist w/o int. m", "crashes", "departures", "demo", "col", "lbb"]
    lines = [" | ".join(cols)]
    for r in rows:
        kept = r["kept"]
        values = [
            f"{r['delay_s']:.2f}",
            str(r["takeovers"]),
            str(r["takeover_steps"]),
            f"{r['time_without_intervention']:.1f}",
            f"{r['distance_without_intervention']:.1f}",
            str(r["crashes"]),
            str(r["departures"]),
            str(kept.get("demo", 0)),
            str(kept.get("col", 0)),
            str(kept.get("lbb", 0)),
        ]
        lines.append(" | ".join(v.rjust(len(c)) for v, c in zip(values, cols)))
    return head + "\n".join(lines)
