"""`lfi overseer`: the simulated expert with a reaction delay, on the bus (services/overseer/service.py)."""

from __future__ import annotations

from typing import Annotated

import typer

from common import bus


def overseer_command(
    run: Annotated[str, typer.Option(help="Run name: the key space lfi/<run>.")] = "default",
    overseer_id: Annotated[str, typer.Option("--id", help="This overseer's id.")] = "sim",
    delay: Annotated[float, typer.Option(help="Median reaction delay k*, s.")] = 0.5,
    jitter: Annotated[float, typer.Option(help="Lognormal spread of the delay (0 = constant).")] = 0.0,
    horizon: Annotated[float, typer.Option(help="Danger: predicted lane departure within this many seconds.")] = 0.8,
    ttc: Annotated[float, typer.Option(help="Danger: time-to-collision below this many seconds.")] = 2.0,
    hold: Annotated[float, typer.Option(help="The expert keeps control until safe this long, s.")] = 1.0,
    seed: Annotated[int, typer.Option(help="Seed of the delay draws.")] = 0,
    connect: bus.ConnectOption = None,
    listen: bus.ListenOption = None,
    mode: bus.ModeOption = None,
    zenoh_config: bus.ZenohConfigOption = None,
):
    """Watch every actor of the run and take over, late, when one is about to leave its lane or crash."""
    from common.logs import setup_logging
    from common.process import stop_on_signals

    setup_logging("overseer", overseer_id)
    from services.overseer.overseer import DangerSettings, DelaySettings, OverseerSettings
    from services.overseer.service import OverseerService

    stop = stop_on_signals()
    settings = OverseerSettings(
        danger=DangerSettings(horizon_s=horizon, ttc_s=ttc), delay=DelaySettings(seconds=delay, jitter=jitter), hold_s=hold, seed=seed
    )
    with bus.open_session(bus.zenoh_options(connect, listen, mode, zenoh_config)) as session:
        OverseerService(session, run, settings, overseer_id).run(stop)
