"""The settings of one overseer process (`lfi overseer`), apart from the service
(services/overseer/service.py) so that the command line offers them without numpy or
pygame. Each field is one option (its docstring the `--help` line) and one key of the
`--config FILE.toml`.

The simulated overseer's settings start from its profile (`common.oversight.overseer_profile`):
`rebase` makes the profile's settings the defaults, so a file or flag overrides only
what it names. The person's settings (`HumanSettings`) apply with ``human = true``
(`--human`) only::

    settings = build(OverseerServiceSettings, given={("profile",): "truck", ("simulated", "seed"): 4})
    settings.simulated.danger.min_gap_m                 # 1.5: the truck profile's
"""

from __future__ import annotations

from dataclasses import dataclass, field

from common import keys
from common.bus import BusSettings
from common.oversight import OverseerProfile, OverseerSettings, overseer_profile
from common.roster import RosterSettings
from common.settings import flag, only, panel
from services.overseer.devices import GamepadMapping, parse_device

SIM, HUMAN = "Simulated overseer", "Human overseer (--human)"


@dataclass
class HumanSettings:
    """A person overseeing one actor."""

    device: str = "gamepad"
    """gamepad (LB held = drive, left stick steers, A brakes), keyboard (a window: hold SPACE, arrows or A/D steer,
    DOWN/B/S brake) or script:PATH, a JSON timeline."""
    actor: str | None = None
    """The actor the person watches (default: the first one seen). Other actors get no verdict from here: run another overseer for them."""
    pace: bool = True
    """Hold each verdict until its step's time has come, so a lockstep simulator runs in real time; --no-pace for a real vehicle."""
    gamepad: GamepadMapping = field(default_factory=GamepadMapping, metadata=only("steer_axis", "deadman_button", "brake_button", "dead_zone"))
    """Which axis and buttons of the pad mean what (the defaults fit an Xbox-style pad)."""

    def __post_init__(self):
        parse_device(self.device)  # ValueError naming the devices
        if self.actor is not None:
            keys.validate_name(self.actor, "actor id")


@dataclass
class OverseerServiceSettings:
    """One overseer process: the simulated expert, late by a reaction delay, or a person."""

    run: str = "default"
    """Run name: the key space lfi/<run>."""
    overseer_id: str | None = field(default=None, metadata=flag("id"))
    """This overseer's id (default: sim, or human with --human)."""
    profile: OverseerProfile = field(default=OverseerProfile.car, metadata=panel(SIM))
    """Base settings: car (highway-env) or truck (the 1/10-scale truck); the options below override it (the defaults shown are the car's)."""
    simulated: OverseerSettings = field(
        default_factory=OverseerSettings,
        metadata=only("delay.jitter", "seed", renamed={"delay.seconds": "delay", "danger.horizon_s": "horizon", "danger.ttc_s": "ttc", "hold_s": "hold"})
        | panel(SIM),
    )
    """The simulated overseer: the danger judgement, the reaction delay, the expert (the rest of it in a config file)."""
    skip_actor: list[str] = field(default_factory=list, metadata=panel(SIM))
    """Leave this actor to another overseer, e.g. a person (repeatable): its states get no verdict from here."""
    human: bool = field(default=False, metadata=panel(HUMAN))
    """A person oversees: hold the deadman to take over, release to hand back."""
    person: HumanSettings = field(default_factory=HumanSettings, metadata=panel(HUMAN))
    """The person's device and the actor they watch."""
    roster: RosterSettings = field(default_factory=RosterSettings, metadata=only("max_actors"))
    """How many actors it keeps state for, and for how long one that shows no liveliness token."""
    heartbeat_s: float = 0.05
    """A vehicle with a watchdog (the truck) hears its newest verdict again this often while its states keep coming, s."""
    bus: BusSettings = field(default_factory=BusSettings)
    """How this overseer joins the bus."""

    def __post_init__(self):
        keys.validate_name(self.run, "run")
        if not self.heartbeat_s > 0:
            raise ValueError(f"heartbeat_s must be > 0, got {self.heartbeat_s}")

    def rebase(self) -> OverseerServiceSettings:
        """The defaults for this profile: its simulated overseer."""
        return OverseerServiceSettings(profile=self.profile, simulated=overseer_profile(self.profile))

    @property
    def ident(self) -> str:
        return self.overseer_id or ("human" if self.human else "sim")
