"""`lfi experiment` (the paper's protocol in one process, services/lab/experiments/experiment.py; its
options are `ExperimentSettings`', services/learner/settings.py), `lfi rollout` (the
data side without learning, services/lab/experiments/rollout.py) and `lfi evaluate` (a policy version
or a reference driver on the fixed test bank, services/lab/experiments/evaluate.py): the commands that
drive the actor, the overseer and the learner together in one process."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated

import typer

from common.options import settings_command
from services.lab.experiments.evaluate import Driver, EvaluateSettings
from services.lab.experiments.rollout import RolloutSweep, rollout
from services.learner.settings import ExperimentSettings, resolves


def runnable(settings: ExperimentSettings, chosen: frozenset[str]) -> None:
    """Refuse, before anything is created, settings that do not resolve, a device that is not
    here, or what one process cannot drive (the real truck)."""
    from services.lab.experiments.experiment import check_simulated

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
    from services.lab.experiments.experiment import run_experiment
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


@settings_command(EvaluateSettings, config=False)
def evaluate_command(
    settings: EvaluateSettings,
    target: Annotated[
        Path | None, typer.Argument(help="A run's folder (its latest checkpoint, or --version's) or one checkpoint file; optional with --driver.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object instead of the table.")] = False,
):
    """Score a policy version (or a reference driver) on the fixed, seeded test bank under the run's overseer and world."""
    from common.logs import setup_logging
    from services.lab.experiments.evaluate import bank_key, describe_episode, format_score, learned_policy, reference_policy, run_settings, score_bank
    from services.lab.experiments.experiment import check_simulated
    from services.learner.checkpoints import CheckpointError

    setup_logging("evaluate")
    bank = settings.bank
    try:
        if settings.driver is None:
            if target is None:
                raise ValueError("give a run's folder or a checkpoint, or --driver for a reference driver")
            s, policy, checkpoint = learned_policy(target, settings.version)
            name, held = f"version {policy.version} ({checkpoint})", True
        else:
            s = run_settings(target) if target is not None else ExperimentSettings().resolved()
            policy, name = reference_policy(settings.driver, s.overseer), f"the reference driver {settings.driver}"
            held = settings.driver != Driver.expert or settings.hold_expert
        check_simulated(s)
    except (ValueError, FileNotFoundError, CheckpointError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    world = s.world.scenario if s.backend == "highway" else f"truck-sim {s.truck_scenario}"
    typer.echo(f"{name} on {bank.episodes} bank episodes of {bank.episode_seconds:g} s ({world}, delay {s.overseer.delay.seconds:g} s)", err=True)
    score = score_bank(s, bank, policy, held=held, on_episode=lambda e: typer.echo(describe_episode(e, bank.episodes), err=True))
    if as_json:
        who = {"driver": str(settings.driver)} if settings.driver is not None else {"version": policy.version, "checkpoint": str(checkpoint)}
        out = {**who, "run": None if target is None else str(target), "steering_held": held, "bank": dataclasses.asdict(bank), "bank_key": bank_key(s, bank)}
        typer.echo(json.dumps(out | score))
    else:
        typer.echo(format_score(score, f"{name}, {world}, steering {'held to the policy limit' if held else 'unheld'}"))
