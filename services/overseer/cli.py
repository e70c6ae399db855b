"""`lfi overseer`: the simulated expert with a reaction delay, or a person (``--human``), on the bus.

The options are the fields of `OverseerServiceSettings` (services/overseer/settings.py),
with `--config FILE.toml` under them. The simulated overseer's settings start from a
profile (``--profile car|truck``, `overseer_profile`); each setting given explicitly
overrides the profile's value. With ``--human`` a person takes over with a gamepad, the
keyboard or a script (services/overseer/devices.py, services/overseer/human.py) and
watches one actor (``--actor``, else the first one seen); the service is the same
(services/overseer/service.py).
"""

from __future__ import annotations

import typer

from common import bus
from common.options import settings_command
from common.settings import leaves
from services.overseer.settings import OverseerServiceSettings

SIMULATED_ONLY = ("profile", "simulated", "skip_actor")
HUMAN_ONLY = ("person",)


def refuse_the_other_kind(settings: OverseerServiceSettings, chosen: frozenset[str]) -> None:
    """A setting of the other kind of overseer would be silently meaningless: say so instead."""
    flags = {leaf.key: f"--{leaf.flag}" for leaf in leaves(OverseerServiceSettings)}
    other = SIMULATED_ONLY if settings.human else HUMAN_ONLY
    wrong = [flags.get(key, key) for key in sorted(chosen) if key.split(".")[0] in other]
    if wrong:
        raise ValueError(f"{', '.join(wrong)} {'do not apply to a person (the delay is their own)' if settings.human else 'need --human'}")


@settings_command(OverseerServiceSettings, check=refuse_the_other_kind)
def overseer_command(settings: OverseerServiceSettings):
    """Watch the run's actors and take over when one is about to leave its lane or crash:
    the simulated expert, late by a reaction delay, or a person (--human)."""
    if settings.human:
        run_human(settings)
    else:
        run_simulated(settings)


def run_simulated(settings: OverseerServiceSettings) -> None:
    from common.logs import setup_logging
    from common.process import stop_on_signals

    setup_logging("overseer", settings.ident)
    from services.overseer.service import OverseerService

    stop = stop_on_signals()
    with bus.open_session(settings.bus.options()) as session:
        OverseerService(
            session,
            settings.run,
            settings.simulated,
            settings.ident,
            skip=frozenset(settings.skip_actor),
            roster=settings.roster,
            heartbeat_s=settings.heartbeat_s,
        ).run(stop)


def run_human(settings: OverseerServiceSettings) -> None:
    import logging

    from common.logs import setup_logging
    from common.process import stop_on_signals
    from services.overseer.devices import DeviceError, open_device
    from services.overseer.human import HumanOverseer

    setup_logging("overseer", settings.ident)
    from services.overseer.service import OverseerService

    log = logging.getLogger("services.overseer.cli")
    person = settings.person
    stop = stop_on_signals()
    # The device first: a missing gamepad or display is reported before anything joins the bus.
    try:
        device = open_device(person.device, gamepad=person.gamepad)
    except DeviceError as e:
        log.error("%s", e)
        raise typer.Exit(2) from e
    try:
        with bus.open_session(settings.bus.options()) as session:
            overseer = HumanOverseer(device, actor=person.actor, pace=person.pace)
            OverseerService(session, settings.run, overseer_id=settings.ident, overseer=overseer, roster=settings.roster, heartbeat_s=settings.heartbeat_s).run(
                stop
            )
    except DeviceError as e:  # unplugged or window closed: nobody can take over, so stop
        log.error("%s", e)
        raise typer.Exit(1) from e
    finally:
        device.close()
