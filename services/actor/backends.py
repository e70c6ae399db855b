"""Which `Vehicle` an actor drives: the registry of backends and their settings.

Three backends implement `services.actor.vehicle.Vehicle`:

- ``highway``: highway-env (scenarios ``highway`` and ``racetrack``; commands follow,
  left, right), lockstep.
- ``truck-sim``: the pybullet 1/10-scale truck among pedestrians (the paper's four
  commands), lockstep, or paced by the wall clock with ``realtime`` (standing in for
  the hardware).
- ``truck``: the real truck (cameras, servo controller, watchdog), real time, from a
  TOML settings file.

`BACKENDS` is the registry of openers over `common.backends.BACKEND_KINDS` (each
backend's commands and overseer profile, which the other services read there);
`backend_info` says what a backend's policy must look like (commands, frame stack and
size) without opening anything; `make_vehicle` opens one::

    settings = BackendSettings(backend="truck-sim", truck_scenario="mixed")
    with make_vehicle(settings, seed=7) as vehicle:
        ob = vehicle.start_episode()
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

from common.backends import BACKEND_KINDS, BackendName, TruckScenario, backend_kind
from common.settings import flag, only
from common.world import WorldSettings


@dataclass(frozen=True)
class Backend:
    """How to describe and open one kind of vehicle (`common.backends.BackendKind`) from `BackendSettings`."""

    shape: Callable[[BackendSettings], tuple[int, int, float, bool]]
    """(frame_stack, frame_size, control_hz, realtime) of one, from its settings."""
    open: Callable[[BackendSettings, int], object]


@dataclass
class BackendSettings:
    """What an actor drives."""

    backend: BackendName = BackendName.highway
    """What this actor drives: highway (highway-env), truck-sim (the pybullet truck) or truck (the real one)."""
    world: WorldSettings = field(default_factory=WorldSettings, metadata=only("scenario", "traffic"))
    """highway: the world's settings (scenario and traffic on the command line; the rest in a config file)."""
    truck_scenario: TruckScenario = TruckScenario.mixed
    """truck-sim: `mixed` (each episode draws one of the four command scenarios) or one command's name;
    truck: the command c_t the truck is given (the scenario set up around it; `mixed` means path)."""
    truck_settings: str | None = field(default=None, metadata=flag("settings"))
    """truck: the truck's TOML settings file (ports, calibration, cameras; see deploy/truck.example.toml)."""
    realtime: bool = False
    """Drive on the wall clock at a fixed control rate, never waiting for the network
    (always on for the real truck; for a simulator it stands in for the hardware)."""

    def __post_init__(self):
        backend_kind(self.backend)  # ValueError naming the backends
        if self.backend == BackendName.truck:
            self.realtime = True  # a real vehicle never waits for the network
        if self.backend == "truck" and not self.truck_settings:
            raise ValueError("the truck backend needs its settings file (--settings truck.toml; see deploy/truck.example.toml)")


@dataclass(frozen=True)
class BackendInfo:
    """What the policy driving a backend must fit."""

    commands: tuple[str, ...]
    frame_stack: int
    frame_size: int
    control_hz: float
    realtime: bool


def backend_info(settings: BackendSettings) -> BackendInfo:
    return BackendInfo(BACKEND_KINDS[settings.backend].commands, *BACKENDS[settings.backend].shape(settings))


def make_vehicle(settings: BackendSettings, seed: int):
    """A new `Vehicle` (connected on `connect()` or on entering it) whose first episode uses `seed` (simulators)."""
    return BACKENDS[settings.backend].open(settings, seed)


def _highway_shape(settings: BackendSettings) -> tuple[int, int, float, bool]:
    w = settings.world.resolved()
    return w.frame_stack, w.frame_size, w.policy_hz, settings.realtime


def _highway_open(settings: BackendSettings, seed: int):
    from services.actor.highway import highway_vehicle

    return highway_vehicle(dataclasses.replace(settings.world, seed=seed), realtime=settings.realtime)


def _truck_sim_shape(settings: BackendSettings) -> tuple[int, int, float, bool]:
    from services.actor.truck_sim_settings import TruckSimSettings

    t = TruckSimSettings()
    return t.frame_stack, t.frame_size, t.policy_hz, settings.realtime


def _truck_sim_open(settings: BackendSettings, seed: int):
    from services.actor.truck_sim import truck_sim_vehicle

    return truck_sim_vehicle(seed=seed, scenario=settings.truck_scenario, realtime=settings.realtime)


def _truck_shape(settings: BackendSettings) -> tuple[int, int, float, bool]:
    from services.actor.truck_settings import load_truck_settings

    assert settings.truck_settings, "BackendSettings requires the truck's settings file"
    t = load_truck_settings(settings.truck_settings)
    return t.frame_stack, t.frame_size, t.control_hz, True


def _truck_open(settings: BackendSettings, seed: int):
    from services.actor.truck import TruckVehicle
    from services.actor.truck_settings import load_truck_settings

    # The truck's episode ids come from its clock (or the settings' first_episode), not
    # from the seed: a restarted truck must never reuse one.
    assert settings.truck_settings, "BackendSettings requires the truck's settings file"
    truck = TruckVehicle(load_truck_settings(settings.truck_settings))
    if settings.truck_scenario != "mixed":
        truck.command = settings.truck_scenario  # the scenario the operator has set up around it
    return truck


BACKENDS: dict[str, Backend] = {
    "highway": Backend(_highway_shape, _highway_open),
    "truck-sim": Backend(_truck_sim_shape, _truck_sim_open),
    "truck": Backend(_truck_shape, _truck_open),
}
