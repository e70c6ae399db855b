"""The contract between a learned policy and its delayed overseer: the policy's
steering changes no faster than the overseer's danger judgement assumes.

p_c (services/overseer/danger.py) asks whether the expert could still recover after
the reaction delay, trying the policy's steering held, or drifting either way at
`DangerSettings.policy_jerk_mps3` of lateral jerk. A freshly cloned policy does not
keep to that: the branched policy's steering jumps by half of full lock in one step
when a lane-change command switches its branch, and nothing an overseer half a second
late sees coming can catch that near the road's edge. `SteeringLimit` holds the
policy's steering to the assumed rate, as a real steering servo holds any driver to
its own; the expert's steering is not held (its recovery is what p_c plays forward).
The limit follows from the speed: at 25 m/s on the highway (wheel angle 0.25 rad at
full lock) 3 m/s³ allow 0.02 of full lock a step at 5 Hz, at 10 m/s on the racetrack
(π/4) 0.04::

    limit = SteeringLimit(jerk_mps3=3.0, dt=0.2)
    steer = limit.apply(wanted=policy_steer, previous=last_applied_steer, features=f)
"""

from __future__ import annotations

from dataclasses import dataclass

from common.driving import Features, wheel_angle_per_step


@dataclass(frozen=True)
class SteeringLimit:
    """How fast the policy's steering may change; see the module docstring."""

    jerk_mps3: float
    """The lateral jerk the policy's steering may ask for, m/s³ (> 0)."""
    dt: float
    """The policy's step, s."""

    def __post_init__(self):
        if not self.jerk_mps3 > 0 or not self.dt > 0:
            raise ValueError(f"a steering limit needs a positive jerk and step, got {self.jerk_mps3} m/s³ and {self.dt} s")

    def max_change(self, features: Features) -> float:
        """The largest change of steer (in units of full lock) allowed in one step."""
        if features.max_steering <= 0:
            return 1.0
        return wheel_angle_per_step(self.jerk_mps3, features.speed, features.wheelbase_half, self.dt) / features.max_steering

    def apply(self, wanted: float, previous: float, features: Features) -> float:
        """`wanted` steer moved no further than `max_change` from `previous` (the steer applied last step)."""
        step = self.max_change(features)
        return float(min(max(wanted, previous - step), previous + step))


def policy_steering_limit(jerk_mps3: float, policy_hz: float) -> SteeringLimit | None:
    """The limit for a policy stepping at `policy_hz` under an overseer that assumes `jerk_mps3`;
    None where the overseer assumes held steering (0, the truck's profile)."""
    return SteeringLimit(jerk_mps3, 1.0 / policy_hz) if jerk_mps3 > 0 else None
