"""The actor loop: one vehicle driving under oversight, one step at a time.

`Actor` is the pure core that the actor service and the in-process experiment both
run. Each step it shows the overseer the step's privileged features, computes its own
policy's action meanwhile (so the overseer's round trip overlaps with inference),
executes the expert's action instead when the verdict says takeover, records the
step in each adder (`Backtracker`), and keeps the metrics::

    actor = Actor("car-0", highway_vehicle(world), policy, LocalOverseerLink(overseer, "car-0"), [backtracker])
    metrics = actor.run(seconds=180)

The vehicle is any `Vehicle` backend (highway-env, the pybullet truck, the real truck).
The overseer link is the only thing that differs between one process and the bus:
`send(episode, features)` then `receive(episode, step) -> Verdict` (lockstep), or
`latest(episode)` (real time: the newest verdict wins and the loop never waits).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from common.driving import DRIVER_EXPERT, DRIVER_POLICY, STEER, ActionError, Features, Verdict, validate_action
from common.metrics import MetricsTracker, RolloutMetrics
from services.actor.backtracker import Backtracker, Step
from services.actor.noise import SteeringNoise
from services.actor.steering_limit import SteeringLimit
from services.actor.vehicle import Vehicle

log = logging.getLogger(__name__)

BRAKE_ACTION = np.array([0.0, 1.0], dtype=np.float32)
"""Straight ahead, braking: what a step does when the policy's action cannot be executed."""


class Policy(Protocol):
    """What drives the car when the expert does not (and may have a `reset()` for new episodes)."""

    version: int

    def act(self, observation: dict) -> np.ndarray: ...


class OverseerLink(Protocol):
    """The overseer as the actor sees it.

    Lockstep: `send` a step's features, then `receive` that step's verdict (waits).
    Real time: `send`, then take the `latest` verdict that has arrived for the episode,
    whatever its step (never waits); `silent_s` says how long ago one last arrived."""

    def send(self, episode: int, features: Features, demonstrate: bool = False) -> None: ...

    def receive(self, episode: int, step: int) -> Verdict: ...

    def latest(self, episode: int) -> Verdict | None: ...

    def silent_s(self) -> float: ...

    def opinion(self) -> np.ndarray | None:
        """The expert's action at the step just judged, whoever drives it, where the link can tell (the dagger mode's label)."""
        ...


class LocalOverseerLink:
    """An overseer in the same process: the verdict is ready as soon as it is asked."""

    def __init__(self, overseer, vehicle_id: str):
        self.overseer, self.vehicle_id = overseer, vehicle_id
        self._verdict: Verdict | None = None

    def send(self, episode: int, features: Features, demonstrate: bool = False) -> None:
        self._verdict = self.overseer.judge(self.vehicle_id, episode, features, demonstrate)

    def opinion(self) -> np.ndarray | None:
        """The expert's action at the step just judged, whoever drives it (the dagger mode's label)."""
        return self.overseer.opinion(self.vehicle_id)

    def receive(self, episode: int, step: int) -> Verdict:
        v = self._verdict
        if v is None or v.episode != episode or v.step != step:
            raise RuntimeError(f"no verdict for episode {episode} step {step}")
        return v

    def latest(self, episode: int) -> Verdict | None:
        v = self._verdict
        return v if v is not None and v.episode == episode else None

    def silent_s(self) -> float:
        return 0.0


class RealTimeClock:
    """A fixed control rate: `wait()` sleeps until the next tick. A step that overran
    its tick is not made up for (ticks are skipped and counted), so a slow step never
    turns into a burst of fast ones."""

    def __init__(self, hz: float, now: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        self.period, self.now, self.sleep = 1.0 / hz, now, sleep
        self.next_tick = now() + self.period
        self.overruns = 0

    def wait(self) -> None:
        t = self.now()
        if t > self.next_tick:
            missed = int((t - self.next_tick) / self.period) + 1
            self.overruns += missed
            self.next_tick += missed * self.period
        self.sleep(max(0.0, self.next_tick - self.now()))
        self.next_tick += self.period


class Actor:
    """Drives one vehicle under oversight; see the module docstring."""

    def __init__(
        self,
        actor_id: str,
        vehicle: Vehicle,
        policy: Policy,
        overseer: OverseerLink,
        adders: Sequence[Backtracker] = (),
        on_step: Callable[[dict], None] | None = None,
        between_steps: Callable[[], None] | None = None,
        demonstration: SteeringNoise | None = None,
        silence_s: float = 0.4,
        steering_limit: SteeringLimit | None = None,
        ask_expert: bool = False,
    ):
        self.actor_id = actor_id
        self.vehicle = vehicle
        self.policy = policy
        self.overseer = overseer
        self.adders = list(adders)
        self.on_step = on_step
        """Called after every step with what happened (telemetry for the monitor)."""
        self.between_steps = between_steps
        """Called between steps: where new weights are swapped in, never inside a step."""
        self.demonstration = demonstration
        """Set while the expert demonstrates: it drives every step, its steering perturbed
        by this noise (labels keep its clean action)."""
        self.silence_s = silence_s
        """Real time only: with no verdict for this long the vehicle is stopped and the
        episode ends ("overseer_silent"); the next one starts once the overseer answers."""
        self.steering_limit = steering_limit
        """Holds the policy's steering to the rate the overseer's danger judgement assumes
        (services/actor/steering_limit.py); None leaves it unheld."""
        self.ask_expert = ask_expert
        """Record the expert's action at every step the policy drives (`Step.expert_opinion`, the dagger mode's
        label); needs an overseer link with `opinion()` (the simulated overseer in the same process)."""
        self.metrics = MetricsTracker()
        self.unusable_actions = 0
        """Steps whose policy action no vehicle may take (non-finite, out of range): braked instead."""
        self.clock: RealTimeClock | None = None
        self.last_end_reason: str | None = None

    def run(self, seconds: float) -> RolloutMetrics:
        """Drive whole episodes until `seconds` of driving time have passed; the last is cut short."""
        driven = 0.0
        while driven < seconds - 1e-9:
            driven += self.run_episode(max_seconds=seconds - driven)
            if self.last_end_reason == "estop":
                log.error("%s: e-stopped; no more driving until a person resets it", self.actor_id)
                break
        return self.metrics.result()

    def _policy_action(self, ob) -> np.ndarray:
        """The policy's action for this step, or braking if it is not one a vehicle may take: a policy's fault never ends the actor."""
        try:
            return validate_action(self.policy.act(ob.policy_input()))
        except ActionError as e:
            self.unusable_actions += 1
            log.error("%s: the policy's action cannot be executed (%s); braking this step", self.actor_id, e)
            return BRAKE_ACTION.copy()

    def _held(self, policy_action: np.ndarray, previous_steer: float, features: Features) -> np.ndarray:
        """The policy's action with its steering held to `steering_limit`, if there is one."""
        if self.steering_limit is None:
            return policy_action
        held = policy_action.copy()
        held[STEER] = self.steering_limit.apply(float(policy_action[STEER]), previous_steer, features)
        return held

    def run_episode(self, max_seconds: float = float("inf"), seed: int | None = None) -> float:
        """One episode (or its first `max_seconds`), reset with `seed` if given (else the vehicle's
        next); returns the seconds driven.

        A real-time vehicle starts an episode only once the overseer has answered its
        first step (it stands braked until then), then keeps its control rate."""
        ob = self.vehicle.start_episode(seed)
        episode = self.vehicle.episode
        features: Features = ob.features
        for adder in self.adders:
            adder.add_first(episode)
        if hasattr(self.policy, "reset"):
            self.policy.reset()
        realtime = self.vehicle.realtime
        start_time, reason = features.sim_time, None
        previous_steer = 0.0  # every episode starts with the wheels straight
        verdict: Verdict | None
        while True:
            if self.between_steps is not None:
                self.between_steps()
            self.overseer.send(episode, features, demonstrate=self.demonstration is not None)
            policy_action = self._policy_action(ob)
            if not realtime or features.step == 0:
                verdict = self.overseer.receive(episode, features.step)
                if realtime:
                    self.clock = RealTimeClock(self.vehicle.control_hz)
            else:
                verdict = self.overseer.latest(episode)
                if verdict is None or self.overseer.silent_s() > self.silence_s:
                    self.vehicle.stop()
                    reason = "overseer_silent"
                    log.warning("%s: no verdict for %.2f s; stopped the vehicle, episode %d ends", self.actor_id, self.overseer.silent_s(), episode)
                    break
            expert_action = None
            if verdict.takeover:
                action, driver = validate_action(verdict.action), DRIVER_EXPERT
                if self.demonstration is not None:
                    expert_action, action = action, validate_action(self.demonstration.apply(action))
            else:
                action, driver = self._held(policy_action, previous_steer, features), DRIVER_POLICY
            opinion = self.overseer.opinion() if self.ask_expert and driver == DRIVER_POLICY else None
            applied = self.vehicle.send_action(action)
            previous_steer = float(np.asarray(applied)[STEER])
            step = Step(
                step=features.step,
                frames=ob.frames,
                speed=float(ob.speed),
                command=int(ob.command),
                action=action,
                driver=driver,
                policy_version=int(self.policy.version),
                sim_time=features.sim_time,
                distance=features.distance,
                expert_action=expert_action,
                expert_opinion=opinion,
            )
            for adder in self.adders:
                adder.add(step)
            if self.clock is not None:
                self.clock.wait()
            ob = self.vehicle.get_observation()
            after: Features = ob.features
            self.metrics.observe(driver, after.distance - features.distance, after.sim_time - features.sim_time)
            if self.on_step is not None:
                self.on_step({"step": step, "features": features, "verdict": verdict, "policy_action": policy_action, "applied": applied, "observation": ob})
            features = after
            if ob.end_reason is not None:
                reason = ob.end_reason
                break
            if features.sim_time - start_time >= max_seconds - 1e-9:
                break
        if reason in ("crash", "departure"):
            log.info("%s: episode %d ended in a %s despite the overseer at t=%.1fs", self.actor_id, episode, reason, features.sim_time)
        if realtime:
            self.vehicle.stop()
        self.last_end_reason = reason
        self.metrics.end_episode(reason)
        for adder in self.adders:
            adder.reset()
        return features.sim_time - start_time
