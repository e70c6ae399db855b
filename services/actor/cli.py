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
    """Join the bus and drive until SIGINT/SIGTERM (or the run's end); exit 1 if the vehicle's hardware fails, the disk is full
    or no overseer answers a state for `LinkSettings.verdict_timeout_s`."""
    from common.durable import DiskFull
    from common.logs import setup_logging
    from common.process import stop_on_signals

    setup_logging("actor", settings.actor_id)
    from services.actor.service import ActorService, OverseerSilent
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
        except OverseerSilent as e:  # the vehicle stands braked; a supervisor (lfi up) starts the actor again
            log.error("%s; the actor ends (its spool keeps what it cut)", e)
            raise typer.Exit(1) from e


@settings_command(EstopSettings)
def estop_command(settings: EstopSettings, actor_id: Annotated[str, typer.Argument(help="The actor (vehicle) to stop.")]):
    """Emergency stop: the vehicle brakes and centres its steering at once and its actor ends; waits for the actor to say so.
    A real truck stays braked (its watchdog latches) until its actor is restarted. Exit 1 if no acknowledgement came."""
    from common import keys
    from common.codec import EstopMessage, encode_estop

    try:
        payload = encode_estop(EstopMessage(actor_id=keys.validate_name(actor_id, "actor id"), reason=settings.reason))
    except ValueError as e:  # KeyNameError is one
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from e
    with bus.open_session(settings.bus.options()) as session:
        answer = send_estop(session, settings.run, actor_id, payload, settings.timeout_s)
        if answer is None and not actor_on_bus(session, settings.run, actor_id):
            typer.echo(f"error: no actor {actor_id} in run {settings.run} (no liveliness token, no acknowledgement): nothing was stopped", err=True)
            raise typer.Exit(1)
    if answer is None:
        typer.echo(
            f"error: e-stop sent to {actor_id} (run {settings.run}) but not acknowledged within {settings.timeout_s:.1f} s: it may still be moving", err=True
        )
        raise typer.Exit(1)
    if answer:
        typer.echo(f"error: {actor_id} refused the e-stop: {answer}", err=True)
        raise typer.Exit(1)
    typer.echo(f"e-stop acknowledged by {actor_id} (run {settings.run}): its vehicle has braked")


def send_estop(session, run: str, actor_id: str, payload: bytes, timeout_s: float) -> str | None:
    """Ask the actor to stop, again every 0.5 s until it answers: "" for an acknowledgement,
    the actor's error text for a refusal, None if nothing came within ``timeout_s``."""
    import time

    import zenoh

    from common import keys
    from common.codec import CodecError, decode_ack

    key, deadline = keys.actor_estop(run, actor_id), time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        # Its own priority and express, never blocking: a query no slow subscriber can hold up.
        replies = session.get(
            key, payload=payload, timeout=min(0.5, left), priority=bus.SAFETY_PRIORITY, express=True, congestion_control=zenoh.CongestionControl.DROP
        )
        for reply in replies:
            if reply.err is not None:
                text = reply.err.payload.to_bytes().decode("utf-8", "replace")
                if text == "Timeout":  # Zenoh's own error when the query ran out of time: nobody refused, ask again
                    continue
                return text or "refused"
            try:
                decode_ack(reply.ok.payload.to_bytes())
                return ""
            except CodecError:
                continue
    return None


def actor_on_bus(session, run: str, actor_id: str) -> bool:
    """Whether the actor's liveliness token is on the bus."""
    from common import keys

    return any(reply.ok is not None for reply in session.liveliness().get(keys.alive(run, "actor", actor_id), timeout=1.0))
