"""`lfi`: the one command line of the system. Sub-commands import their heavy
dependencies (torch, simulators, zenoh) inside themselves, so `lfi --help` is instant."""

from __future__ import annotations

import typer

from services.actor.cli import rollout_command
from services.learner.cli import experiment_command

app = typer.Typer(
    help="Safe robot learning from delayed interventions (LfI with backtracking and hierarchical sub-goal policies).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
app.command("rollout")(rollout_command)
app.command("experiment")(experiment_command)


@app.callback()
def main() -> None:
    """Safe robot learning from delayed interventions. Start with `lfi rollout --help` or `deploy/up.sh`."""


if __name__ == "__main__":
    app()
