"""The simulated truck's settings (`TruckSimSettings`) and its scenarios, without pybullet:
the env (services/actor/truck_sim.py) and its pedestrians
(services/actor/truck_pedestrians.py) both read them, and a command checks them before
any simulator is loaded."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from common.driving import TRUCK_COMMAND_NAMES

SCENARIOS = ("mixed",) + TRUCK_COMMAND_NAMES


@dataclass
class TruckSimSettings:
    """Settings of the simulated truck's world (pybullet backend)."""

    scenario: str = "mixed"
    """`mixed` (episode seed s drives command s mod 4: path, pedestrian, confront, cross) or one command's name."""
    seed: int = 0
    """Seed of the first episode; episode i uses seed + i unless reset() is given one."""
    track: int = 0
    """Seed of the path's shape: it is the same for every episode and actor with the same track (one map)."""
    policy_hz: float = 5.0
    """Agent steps per simulated second (the paper drove at 4 frames/s)."""
    physics_hz: float = 120.0
    """Physics steps per simulated second; a whole multiple of policy_hz."""
    frame_size: int = 84
    """Side of the square grayscale frame, pixels."""
    frame_stack: int = 4
    """Frames per observation (the newest last)."""
    camera_fov_deg: float = 65.0
    """Field of view of the ego camera (vertical = horizontal), degrees."""
    camera_height_m: float = 0.3
    """Height of the ego camera above the ground, m."""
    camera_pitch_deg: float = 15.0
    """How far the ego camera looks down, degrees."""
    target_speed: float = 1.75
    """Speed the speed controller holds unless braking, m/s."""
    max_steering: float = 0.45
    """Angle of the steering hinges at steer = ±1, rad."""
    accel: float = 1.0
    """Acceleration of the speed controller towards the target speed, m/s² (gentle: a
    truck that sets off hard next to a person outruns a delayed overseer's brake)."""
    brake_decel: float = 4.0
    """Deceleration while braking, m/s² (the truck stops; it never reverses)."""
    episode_seconds: float = 120.0
    """Episodes are truncated after this much simulated time."""
    path_width: float = 1.6
    """Width of the path between its edge lines, m (the truck is 0.3 m wide)."""
    loop_radius: float = 11.0
    """Mean radius of the closed path, m."""
    min_bend_radius: float = 3.0
    """The path bends no tighter than this, m."""
    walk_speed: tuple[float, float] = (0.8, 1.2)
    """Pedestrians walk at a uniform random speed in this range, m/s."""
    follow_start_gap: tuple[float, float] = (2.5, 4.0)
    """pedestrian: how far ahead the person starts, bumper to body, m."""
    follow_pause_every_s: tuple[float, float] = (8.0, 16.0)
    """pedestrian: the person stops after walking this long (uniform random), s."""
    follow_pause_s: tuple[float, float] = (1.0, 3.0)
    """pedestrian: and stands still this long, s."""
    confront_spacing_m: tuple[float, float] = (14.0, 22.0)
    """confront: people coming towards the truck appear this far ahead of it, m."""
    confront_lateral: tuple[float, float] = (-0.55, -0.35)
    """confront: they walk at this offset from the path's centre (negative: left half), m."""
    cross_spacing_m: tuple[float, float] = (8.0, 14.0)
    """cross: the next crossing point lies this far ahead of the truck once the last is passed, m."""
    cross_trigger_m: tuple[float, float] = (3.0, 5.5)
    """cross: the person steps out when the truck's bumper is this far from the crossing point, m."""
    cross_waiting_offset: tuple[float, float] = (0.5, 1.0)
    """cross: the person waits this far beside the path's edge, m."""

    def resolved(self) -> TruckSimSettings:
        """A validated copy."""
        if self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; choose one of {SCENARIOS}")
        ratio = self.physics_hz / self.policy_hz
        if abs(ratio - round(ratio)) > 1e-9 or ratio < 1:
            raise ValueError("physics_hz must be a whole multiple of policy_hz")
        if self.min_bend_radius >= self.loop_radius:
            raise ValueError("min_bend_radius must be below loop_radius")
        return dataclasses.replace(self)

    @property
    def dt(self) -> float:
        return 1.0 / self.policy_hz

    @property
    def substeps(self) -> int:
        return round(self.physics_hz / self.policy_hz)

    def command_for(self, seed: int) -> int:
        """The command (scenario) of the episode with this seed."""
        if self.scenario == "mixed":
            return seed % len(TRUCK_COMMAND_NAMES)
        return TRUCK_COMMAND_NAMES.index(self.scenario)
