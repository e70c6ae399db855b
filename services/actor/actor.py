"""The actor loop: one vehicle driving under oversight, one step at a time.

`Actor` is the pure core that the actor service and the in-process experiment both
run. Each step it shows the overseer the step's privileged features, computes its own
policy's action meanwhile (so the overseer's round trip overlaps with inference),
executes the expert's action instead when the verdict says takeover, records the
step in each adder (`Backtracker`), and keeps the metrics::

    actor = Actor("car-0", env, policy, LocalOverseerLink(overseer, "car-0"), [backtracker])
    metrics = actor.run(seconds=180)

The overseer link is the only thing that differs between one process and the bus:
`send(episode, features)` then `receive(episode, step) -> Verdict`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from common.driving import DRIVER_EXPERT, DRIVER_POLICY, Features, Verdict, validate_action
from common.metrics import MetricsTracker, RolloutMetrics
from services.actor.backtracker import Backtracker, Step
from services.actor.noise import SteeringNoise

log = logging.getLogger(__name__)


class Policy(Protocol):
    """What drives the car when the expert does not (and may have a `reset()` for new episodes)."""

    version: int

    def act(self, observation: dict) -> np.ndarray: ...


class OverseerLink(Protocol):
    def send(self, episode: int, features: Features, demonstrate: bool = False) -> None: ...

    def receive(self, episode: int, step: int) -> Verdict: ...


class LocalOverseerLink:
    """An overseer in the same process: the verdict is ready as soon as it is asked."""

    def __init__(self, overseer, vehicle_id: str):
        self.overseer, self.vehicle_id = overseer, vehicle_id
        self._verdict: Verdict | None = None

    def send(self, episode: int, features: Features, demonstrate: bool = False) -> None:
        self._verdict = self.overseer.judge(self.vehicle_id, episode, features, demonstrate)

    def receive(self, episode: int, step: int) -> Verdict:
        v = self._verdict
        if v is None or v.episode != episode or v.step != step:
            raise RuntimeError(f"no verdict for episode {episode} step {step}")
        return v


class Actor:
    """Drives one vehicle under oversight; see the module docstring."""

    def __init__(
        self,
        actor_id: str,
        env,
        policy: Policy,
        overseer: OverseerLink,
        adders: Sequence[Backtracker] = (),
        on_step: Callable[[dict], None] | None = None,
        between_steps: Callable[[], None] | None = None,
        demonstration: SteeringNoise | None = None,
    ):
        self.actor_id = actor_id
        self.env = env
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
        self.metrics = MetricsTracker()

    def run(self, seconds: float) -> RolloutMetrics:
        """Drive whole episodes until `seconds` of simulated time have passed; the last is cut short."""
        driven = 0.0
        while driven < seconds - 1e-9:
            driven += self.run_episode(max_seconds=seconds - driven)
        return self.metrics.result()

    def run_episode(self, max_seconds: float = float("inf")) -> float:
        """One episode (or its first `max_seconds`); returns the simulated seconds driven."""
        obs, info = self.env.reset()
        episode = self.env.episode
        features: Features = info["features"]
        for adder in self.adders:
            adder.add_first(episode)
        if hasattr(self.policy, "reset"):
            self.policy.reset()
        start_time, reason = features.sim_time, None
        while True:
            if self.between_steps is not None:
                self.between_steps()
            self.overseer.send(episode, features, demonstrate=self.demonstration is not None)
            policy_action = validate_action(self.policy.act(obs))
            verdict = self.overseer.receive(episode, features.step)
            expert_action = None
            if verdict.takeover:
                action, driver = validate_action(verdict.action), DRIVER_EXPERT
                if self.demonstration is not None:
                    expert_action, action = action, validate_action(self.demonstration.apply(action))
            else:
                action, driver = policy_action, DRIVER_POLICY
            step = Step(
                step=features.step,
                frames=obs["frames"],
                speed=float(obs["speed"]),
                command=int(obs["command"]),
                action=action,
                driver=driver,
                policy_version=int(self.policy.version),
                sim_time=features.sim_time,
                distance=features.distance,
                expert_action=expert_action,
            )
            for adder in self.adders:
                adder.add(step)
            obs, _, terminated, truncated, info = self.env.step(action)
            after: Features = info["features"]
            self.metrics.observe(driver, after.distance - features.distance, after.sim_time - features.sim_time)
            if self.on_step is not None:
                self.on_step({"step": step, "features": features, "verdict": verdict, "policy_action": policy_action})
            features = after
            if terminated or truncated:
                reason = info["end_reason"]
                break
            if features.sim_time - start_time >= max_seconds - 1e-9:
                break
        if reason in ("crash", "departure"):
            log.info("%s: episode %d ended in a %s despite the overseer at t=%.1fs", self.actor_id, episode, reason, features.sim_time)
        self.metrics.end_episode(reason)
        for adder in self.adders:
            adder.reset()
        return features.sim_time - start_time
