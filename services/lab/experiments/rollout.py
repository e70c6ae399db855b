"""Roll a scripted policy out under the delayed overseer and count what each mode keeps.

This is the data side of the paper on its own, with no learning: how often the
overseer steps in for a given driver and reaction delay, whether anything gets past
it, and how many labelled frames demo, col and lbb would send to the learner.
`lfi rollout` (services/lab/experiments/cli.py) is its command line: its options are the fields of
`RolloutSweep`, one rollout per reaction delay. It composes the actor and the overseer
in one process, so it lives above both; they are loaded when a rollout drives, so that
`--help` loads no simulator::

    metrics = rollout(RolloutSettings(world=WorldSettings(scenario="racetrack"), minutes=1.0))
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from common.backends import BACKEND_KINDS, BackendName, SimulatorName, TruckScenario
from common.collection import PAPER_MODES, BacktrackSettings
from common.oversight import OverseerSettings, overseer_profile
from common.settings import flag, only
from common.world import Scenario, WorldSettings

if TYPE_CHECKING:
    from common.metrics import RolloutMetrics


class ScriptedDriver(enum.StrEnum):
    """A deliberately poor driver (services/actor/policies.py)."""

    zero = "zero"
    """Never steers or brakes."""
    random = "random"
    """Wandering steering."""
    expert = "expert"
    """The overseer's own expert driving cleanly: every takeover it gets is a false alarm."""


@dataclass
class RolloutSettings:
    """One rollout: a scripted driver on one world under one overseer."""

    world: WorldSettings = field(default_factory=WorldSettings, metadata=only("scenario", "traffic", "seed"))
    """The highway-env world (backend `highway`); its seed also seeds every backend's first
    episode, the driver and the overseer's delays."""
    backend: SimulatorName = SimulatorName.highway
    """highway (highway-env) or truck-sim (the pybullet truck among pedestrians; the truck overseer profile)."""
    truck_scenario: TruckScenario = TruckScenario.mixed
    """truck-sim: mixed, or one of path, pedestrian, confront, cross."""
    overseer: OverseerSettings = field(default_factory=OverseerSettings, metadata=only("delay.jitter"))
    """The overseer (its step rate follows the vehicle's, its seed the world's)."""
    backtrack: BacktrackSettings = field(default_factory=BacktrackSettings, metadata=only("m", "k"))
    """M and k of the segments counted; every collection mode is counted."""
    policy: ScriptedDriver = ScriptedDriver.zero
    """Scripted driver: zero (no steering, no braking), random (wandering steering), or expert (the
    overseer's expert driving cleanly, so its takeovers are the overseer's false alarms)."""
    minutes: float = 3.0
    """Simulated minutes to drive (per delay)."""


@dataclass
class RolloutSweep:
    """`lfi rollout`: one rollout per reaction delay, the overseer sized by the backend's profile."""

    rollout: RolloutSettings = field(default_factory=lambda: RolloutSettings(world=WorldSettings(scenario=Scenario.racetrack)))
    """What each rollout drives."""
    delays: list[float] = field(default_factory=lambda: [0.0, 0.5, 1.5], metadata=flag("delay"))
    """Overseer reaction delay, s; repeat for a sweep."""

    def rebase(self) -> RolloutSweep:
        """The defaults for this backend: its overseer profile (`common.backends.BACKEND_KINDS`)."""
        base = RolloutSweep()
        profile = overseer_profile(BACKEND_KINDS[self.rollout.backend].overseer_profile)
        base.rollout = dataclasses.replace(base.rollout, backend=self.rollout.backend, overseer=profile)
        return base

    def each(self) -> list[tuple[float, RolloutSettings]]:
        """(delay, the rollout with that reaction delay) for each delay of the sweep."""
        r = self.rollout
        return [
            (d, dataclasses.replace(r, overseer=dataclasses.replace(r.overseer, delay=dataclasses.replace(r.overseer.delay, seconds=d)))) for d in self.delays
        ]


def rollout(settings: RolloutSettings, on_step=None) -> RolloutMetrics:
    """Drive `settings.minutes` of simulated time; the metrics include frames kept per mode."""
    from services.actor.actor import Actor, LocalOverseerLink
    from services.actor.backends import BackendSettings, make_vehicle
    from services.actor.backtracker import Backtracker
    from services.actor.policies import CleanExpert, scripted_policy
    from services.overseer.expert import Expert
    from services.overseer.overseer import Overseer

    world = settings.world
    vehicle = make_vehicle(BackendSettings(backend=BackendName(settings.backend), world=world, truck_scenario=settings.truck_scenario), seed=world.seed)
    overseer_settings = dataclasses.replace(settings.overseer, policy_hz=vehicle.control_hz, seed=world.seed)
    kept = dict.fromkeys(PAPER_MODES, 0)

    def counter(mode):
        def sink(segment):
            kept[mode] += segment.n_labelled

        return sink

    adders = [Backtracker(dataclasses.replace(settings.backtrack, mode=m), counter(m), "rollout") for m in PAPER_MODES]
    if settings.policy == ScriptedDriver.expert:
        policy = CleanExpert(Expert(overseer_settings.expert))
        on_step = policy.watching(on_step)
    else:
        policy = scripted_policy(settings.policy, world.seed)
    actor = Actor("rollout", vehicle, policy, LocalOverseerLink(Overseer(overseer_settings), "rollout"), adders, on_step=on_step)
    try:
        metrics = actor.run(settings.minutes * 60.0)
    finally:
        vehicle.disconnect()
    metrics.kept = kept
    return metrics
