"""The overseer's settings, apart from the overseer (services/overseer/), so that
every part that names them loads no more than these dataclasses: the overseer service
runs by them, the learner records them in its run's ``config.toml``, rollout and the
one-process experiment build the overseer from them, and each backend names the
profile that suits its scale (`common.backends`)::

    settings = overseer_profile("truck")      # the 1/10-scale truck's gaps and margins
    delay = settings.delay.sample_steps(rng, dt=0.2)
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # only named: a command line reads these settings without loading numpy
    import numpy as np


@dataclass
class ExpertSettings:
    """Gains and thresholds of the lane-following expert."""

    kp_lateral: float = 1 / 0.6
    """Lateral-speed command per metre of offset, 1/s (up to `gain_speed`)."""
    kp_heading: float = 1 / 0.2
    """Heading-rate command per radian of heading error, 1/s (up to `gain_speed`)."""
    gain_speed: float = 10.0
    """Above this speed, m/s, both gains fall as gain_speed / speed: the corrections ask for the sideways
    acceleration they would at this speed, so at the highway's 25 m/s the expert steers within the rate the
    policy is held to (services/actor/steering_limit.py) and its labels are actions the policy may take
    (this project's expert before: the same gains at every speed, which at 25 m/s swing across the lane under
    that rate; 0 keeps them at every speed)."""
    tau_pursuit: float = 0.1
    """Look-ahead of the curvature feed-forward, s."""
    max_heading_command: float = math.pi / 4
    """Largest heading the expert aims relative to the lane, rad."""
    max_lateral_speed: float = 1.5
    """Largest speed across the lane the expert aims for, m/s: a lane change of 4 m takes ~3.5 s at
    the highway's 25 m/s (this project's expert before: unbounded, so a lane change ran at full lock)."""
    yield_clearance_m: float = 3.0
    """While a lane change is commanded and the car has not crossed into the target lane yet, the expert keeps
    to the lane it is leaving as long as a vehicle is alongside on the target side (now or within the look-ahead
    of `Features.clear_left/right`) closer than this, m: a car in the next lane is ~2 m away, one two lanes over
    ~6 m. Without it (0, this project's expert before) the expert, taking over from a policy that had slowed
    far below the traffic, steered into a car coming up from behind in the target lane (a crash past the
    overseer on the test bank)."""
    brake_ttc_s: float = 3.0
    """Brake when time-to-collision with the car ahead drops below this, s."""
    brake_headway_s: float = 0.8
    """Brake when the gap ahead is shorter than this many seconds of travel (plus `brake_gap_m`)."""
    brake_gap_m: float = 2.0
    """Standstill gap the expert keeps to what is ahead, m."""
    brake_release_ttc_s: float = 5.0
    """Once braking, the expert keeps braking until time-to-collision is above this, s (hysteresis: one braking
    step at 5 m/s² ends the bang-bang rule's reason, so without it the brake label flips every other step,
    49 % of steps; equal to `brake_ttc_s` (and the headways equal): bang-bang, this project's expert before)."""
    brake_release_headway_s: float = 1.2
    """Once braking, the expert keeps braking until the gap ahead is longer than this many seconds of travel (plus `brake_gap_m`)."""


@dataclass
class DangerSettings:
    """The danger judgement p_c (services/overseer/danger.py): would the expert, taking
    over only after the reaction delay, still keep the car in its corridor, clear of the
    vehicles alongside and short of the car ahead?"""

    horizon_s: float = 1.0
    """How long the expert's recovery is followed after the takeover, s; the prediction
    looks the reaction delay plus this far ahead."""
    departure_margin_m: float = 0.0
    """How far the car's centre may pass the corridor's edge before it counts as a departure, m."""
    ttc_s: float = 2.0
    """Danger when time-to-collision with the car ahead is below this, s."""
    min_gap_m: float = 2.0
    """Danger when the gap to the car ahead is below this, m, now or after braking that starts after the delay."""
    side_margin_m: float = 0.5
    """Danger when the car is predicted to come this close to a vehicle alongside, m."""
    brake_decel: float = 5.0
    """Deceleration the expert's braking is counted on, m/s² (highway-env's `WorldSettings.brake_decel`)."""
    policy_jerk_mps3: float = 3.0
    """How fast the policy may be assumed to keep changing its steering during the delay, as
    the rate of change of the lateral acceleration it steers for, m/s³ (both ways are tried;
    a physical rate, so one value suits the slow racetrack and the fast highway); 0 assumes
    it holds its current steering. Behaviour-cloned policies change theirs by up to ~0.2 of
    full lock a step; 3 catches the slow drifts, more flags the expert's own bends."""
    policy_bend_error: float = 0.5
    """In a bend the policy may be assumed to miss the steering the bend needs by up to this
    fraction of it during the delay (both ways are tried: 1 = it may drive straight on, or
    turn twice as hard); 0 leaves it to `policy_jerk_mps3`."""
    min_policy_s: float = 0.0
    """The policy is assumed to keep steering at least this long before the expert's recovery,
    however short the delay, s (a margin for a vehicle whose recovery is less certain; braking
    is judged on the delay alone)."""
    policy_change_s: float = 0.8
    """How long such an excursion of the policy's steering (`policy_jerk_mps3`,
    `policy_bend_error`) is assumed to last before it steers as it did, s: the default delay
    plus the step before danger can be called again. Longer delays are not assumed to bring
    longer excursions (were they, no state would be safe to hand back at 1.5 s)."""
    delay_z: float = 1.2816
    """With a jittered delay, the prediction assumes the delay this many log-sigmas above the
    median (1.2816: the 90th percentile, so a longer one comes in one takeover in ten)."""
    confirm_steps: int = 2
    """Consecutive dangerous steps before the overseer reacts: one-step glitches of the
    prediction (a yaw rate one step stale where a bend begins) are not a threat. The
    reaction delay still counts from the first of them."""

    def reaction_steps(self, delay: DelaySettings, dt: float) -> int:
        """Steps the policy still drives after the first dangerous step: the delay (at `delay_z`),
        or the confirmation if that takes longer."""
        median = delay.steps * dt if delay.steps is not None else delay.seconds
        assumed = DelaySettings(seconds=median * math.exp(delay.jitter * self.delay_z))
        return max(assumed.steps_without_jitter(dt), self.confirm_steps - 1)


@dataclass
class DelaySettings:
    """The reaction delay k* between the danger judgement and the takeover."""

    seconds: float = 0.5
    """Median reaction delay, s (rounded to the nearest whole step, halves up)."""
    jitter: float = 0.0
    """Spread of a lognormal delay (sigma of log-delay); 0 gives a constant delay."""
    steps: int | None = None
    """A delay in whole steps, overriding `seconds` (then jitter still applies)."""

    def sample_steps(self, rng: np.random.Generator, dt: float) -> int:
        median = self.steps * dt if self.steps is not None else self.seconds
        if median < 0:
            raise ValueError("reaction delay must be >= 0")
        delay = median * math.exp(self.jitter * rng.standard_normal()) if self.jitter > 0 else median
        return _whole_steps(delay, dt)

    def steps_without_jitter(self, dt: float) -> int:
        """The median delay in whole steps (what `sample_steps` draws when there is no jitter)."""
        return _whole_steps(self.steps * dt if self.steps is not None else self.seconds, dt)


def _whole_steps(delay: float, dt: float) -> int:
    # Half a step rounds up: a 0.5 s delay at 5 Hz is 3 steps, never early.
    return int(math.floor(delay / dt + 0.5 + 1e-9))


@dataclass
class OverseerSettings:
    """Settings of the simulated overseer."""

    danger: DangerSettings = field(default_factory=DangerSettings)
    delay: DelaySettings = field(default_factory=DelaySettings)
    expert: ExpertSettings = field(default_factory=ExpertSettings)
    hold_s: float = 1.0
    """The expert keeps control until the vehicle has been safe this long, s."""
    handback_clearance_m: float = 2.5
    """Control is handed back only while no vehicle is alongside closer than this, m."""
    policy_hz: float = 5.0
    """Step rate of the vehicles watched (converts seconds to steps)."""
    seed: int = 0
    """Seed of the reaction-delay draws."""


class OverseerProfile(enum.StrEnum):
    """Which scale the overseer's gaps and margins are sized for."""

    car = "car"
    """highway-env: metres of a real road."""
    truck = "truck"
    """The 1/10-scale truck among pedestrians, simulated or real."""


def overseer_profile(name: str) -> OverseerSettings:
    """Scale-dependent defaults per kind of vehicle: `car` (highway-env, metres of a real
    road) or `truck` (the 1/10-scale truck among pedestrians, simulated or real)."""
    if name == "car":
        return OverseerSettings()
    if name == "truck":
        # Sized on the pybullet truck (services/actor/truck_sim.py) at 1.75 m/s under a
        # 0.5 s delay (0.6 s from the first dangerous step to the takeover): the path's
        # half-width is crossed in about a second, so the truck is taken to keep its
        # steering for 1.5 s before the expert's recovery (followed for 1 s; the recovery
        # of the pybullet truck is less certain than the model's); a person ahead may stop,
        # and 0.6 s of reaction plus braking take ~1.4 m, so the overseer keeps control
        # while the truck is within 1.5 m or 2.5 s of one. The expert brakes before either
        # (3 s, 1.7 m standstill gap), so it alone is rarely judged in danger. The car's
        # allowance for a policy changing its steering is sized in metres per second³; at
        # walking pace it would flag the expert's own driving most of the time, so the
        # truck's policy is taken to hold its steering.
        return OverseerSettings(
            danger=DangerSettings(horizon_s=1.0, min_policy_s=1.5, ttc_s=2.5, min_gap_m=1.5, side_margin_m=0.2, policy_jerk_mps3=0.0, policy_bend_error=0.0),
            expert=ExpertSettings(brake_ttc_s=3.0, brake_headway_s=0.8, brake_gap_m=1.7, brake_release_ttc_s=3.0, brake_release_headway_s=0.8),
            handback_clearance_m=0.6,
        )
    raise ValueError(f"unknown overseer profile {name!r}; choose one of {OVERSEER_PROFILES}")


OVERSEER_PROFILES = tuple(p.value for p in OverseerProfile)
