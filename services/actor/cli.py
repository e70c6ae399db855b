"""`lfi actor` (one vehicle on the bus, services/actor/service.py) and `lfi estop`.

Their options are the fields of `ActorServiceSettings` and `EstopSettings`
(services/actor/settings.py), each with `--config FILE.toml` under the flags."""

from __future__ import annotations

import logging
from typing import Annotated

import typer

from common import bus
from common.options import settings_command
from services.actor.settings import ActorServiceSettings, EstopSettings


@settings_command(ActorServiceSettings)
def actor_command(settings: ActorServiceSettings):
    """One vehicle: drives the phases the learner schedules, under the overseer, and ships its segments."""
    from services.actor.backends import backend_info

    try:
        backend_info(settings.vehicle)  # a truck's settings file is read and checked here, before joining the bus
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    drive(settings)


def drive(settings: ActorServiceSettings) -> None:
    """Join the bus and drive until SIGINT/SIGTERM (or the run's end); exit 1 if the vehicle's hardware fails or the disk is full."""
    from common.durable import DiskFull
    from common.logs import setup_logging
    from common.process import stop_on_signals

    setup_logging("actor", settings.actor_id)
    from services.actor.service import ActorService
    from services.actor.truck_io import CameraError

    log = logging.getLogger("lfi.actor")
    stop = stop_on_signals()
    with bus.open_session(settings.bus.options()) as session:
        try:
            ActorService(session, settings).run(stop)
        except DiskFull as e:  # the spool's disk: no segment can be kept, so none may be cut
            log.error("%s: the actor stops; what it spooled stays there and is sent when it starts again", e)
            raise typer.Exit(1) from e
        except (OSError, CameraError) as e:  # the vehicle's hardware: a serial port or a camera that does not open
            log.error("cannot drive %s: %s", settings.vehicle.backend, e)
            raise typer.Exit(1) from e


@settings_command(EstopSettings)
def estop_command(settings: EstopSettings, actor_id: Annotated[str, typer.Argument(help="The actor (vehicle) to stop.")]):
    """Emergency stop: the vehicle brakes and centres its steering at once and its actor ends.
    A real truck stays braked (its watchdog latches) until its actor is restarted."""
    from common import keys
    from common.codec import EstopMessage, encode_estop

    try:
        payload = encode_estop(EstopMessage(actor_id=keys.validate_name(actor_id, "actor id"), reason=settings.reason))
    except ValueError as e:  # KeyNameError is one
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    with bus.open_session(settings.bus.options()) as session:
        bus.put_reliable(session, keys.actor_estop(settings.run, actor_id), payload, express=True)
    typer.echo(f"e-stop sent to {actor_id} (run {settings.run})")
