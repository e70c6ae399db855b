"""`lfi`: the one command line of the system. Sub-commands import their heavy
dependencies (torch, simulators, zenoh) inside themselves, so `lfi --help` is instant."""

from __future__ import annotations

from typing import Annotated

import typer

from common.help import HelpCommand
from common.options import settings_command
from services.actor.cli import actor_command, estop_command
from services.lab.experiments.cli import evaluate_command, experiment_command, rollout_command
from services.lab.experiments.sweep_cli import report_command, sweep_command
from services.lab.launcher.credentials import CredentialsSettings, credentials_command
from services.lab.launcher.up import UpSettings, up_command
from services.lab.proofs.bench import bench_command
from services.lab.proofs.fuzz_cli import fuzz_command
from services.lab.proofs.two_hosts import TwoHostSettings, two_hosts_command
from services.learner.cli import dataset_app, export_command, learner_command
from services.monitor.cli import monitor_command
from services.overseer.cli import overseer_command
from services.router import router_command

app = typer.Typer(
    help="Safe robot learning from delayed interventions (LfI with backtracking and hierarchical sub-goal policies).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
app.command("rollout", cls=HelpCommand)(rollout_command)
app.command("experiment", cls=HelpCommand)(experiment_command)
app.command("evaluate", cls=HelpCommand)(evaluate_command)
app.command("sweep", cls=HelpCommand)(sweep_command)
app.command("report", cls=HelpCommand)(report_command)
app.command("router", cls=HelpCommand)(router_command)
app.command("learner", cls=HelpCommand)(learner_command)
app.command("overseer", cls=HelpCommand)(overseer_command)
app.command("actor", cls=HelpCommand)(actor_command)
app.command("estop", cls=HelpCommand)(estop_command)
app.command("monitor", cls=HelpCommand)(monitor_command)
app.command("bench", cls=HelpCommand)(bench_command)
app.command("fuzz", cls=HelpCommand)(fuzz_command)
app.command("up", cls=HelpCommand)(settings_command(UpSettings)(up_command))
app.command("credentials", cls=HelpCommand)(settings_command(CredentialsSettings, config=False)(credentials_command))
app.command("two-hosts", cls=HelpCommand)(settings_command(TwoHostSettings, config=False)(two_hosts_command))
app.command("export", cls=HelpCommand)(export_command)
app.add_typer(dataset_app, name="dataset")


def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"lfi {version('lfi')}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", help="Print the installed version of lfi and exit.", callback=_print_version, is_eager=True)] = False,
) -> None:
    """Safe robot learning from delayed interventions. Start with `lfi rollout --help` or `deploy/up.sh`."""


def run() -> None:
    """The `lfi` entry point: the app, with an unreachable router or an unusable credentials file said in one line,
    not a traceback; started by a launcher, it ends with the launcher (`common.process.die_with_launcher`)."""
    from common.bus import BusUnreachable
    from common.credentials import CredentialsError
    from common.process import die_with_launcher

    die_with_launcher()  # a service that `lfi up` started ends when it does
    try:
        app()
    except (BusUnreachable, CredentialsError) as e:
        typer.echo(f"error: {e}", err=True)
        raise SystemExit(1) from None


if __name__ == "__main__":
    run()
