"""The backend interface: what the actor drives, whether simulated or real.

In the spirit of LeRobot's ``Robot``: a `Vehicle` is connected, observed, sent
actions (and says what it really applied), stopped, and disconnected; it is a context
manager so a crash in the actor still disconnects (and brakes) it. The actor loop
never knows which backend it drives::

    with make_vehicle("truck-sim", settings) as vehicle:
        ob = vehicle.start_episode(seed=7)
        while ob.end_reason is None:
            applied = vehicle.send_action(policy.act(ob.policy_input()))
            ob = vehicle.get_observation()

Two clocks: a *lockstep* vehicle (`realtime = False`, the simulators)
advances one control step per `send_action`, so the actor may wait for the overseer
as long as it likes; a *real-time* vehicle (`realtime = True`: the truck, or a
simulator paced by the wall clock) moves on by itself, and the actor must keep its
fixed control rate and never wait on the network.

Each backend names its own commands c_t (`commands`); the policy has one branch per
command. `Observation.features` are the privileged `Features` the simulated overseer
and the metrics read; a real truck fills what it can measure or estimate.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from common.driving import Features, validate_action


@dataclass(frozen=True)
class Observation:
    """What a vehicle shows after a step (or at the start of an episode)."""

    frames: np.ndarray
    """(frame_stack, frame_size, frame_size) uint8, newest frame last."""
    speed: float
    """m/s."""
    command: int
    """c_t, an index into the vehicle's `commands`."""
    features: Features
    end_reason: str | None = None
    """None while the episode goes on; else why it ended (crash, departure, time_limit, estop)."""

    def policy_input(self) -> dict:
        """The part of the observation the policy may see (camera, speed, command)."""
        return {"frames": self.frames, "speed": np.float32(self.speed), "command": int(self.command)}

    @property
    def failed(self) -> bool:
        return self.end_reason in ("crash", "departure")


class Vehicle(ABC):
    """One vehicle an actor drives; see the module docstring."""

    commands: tuple[str, ...]
    """Names of the commands c_t this vehicle takes, in index order."""
    realtime: bool = False
    """True if the world moves on by itself between calls (hardware, or a paced simulator)."""
    watchdog_s: float | None = None
    """A vehicle with a watchdog: it brakes after this long without a `heartbeat` (the overseer heartbeats it)."""
    control_hz: float = 5.0
    """Control steps per second."""
    frame_stack: int = 4
    frame_size: int = 84

    def connect(self) -> None:
        """Open the simulator or the hardware. Idempotent."""

    @abstractmethod
    def start_episode(self, seed: int | None = None) -> Observation:
        """Begin an episode (a simulator resets; the truck starts counting) and observe its first step."""

    @abstractmethod
    def get_observation(self) -> Observation:
        """The current observation: after the last `send_action` (lockstep), or now (real time)."""

    @abstractmethod
    def send_action(self, action) -> np.ndarray:
        """Apply ``[steer, brake]`` (validated by `common.driving.validate_action`; an illegal
        action raises `ActionError` and touches nothing) and return what was really applied."""

    def stop(self) -> None:
        """Brake and centre the steering now (the watchdog's and the e-stop's action)."""

    def heartbeat(self) -> None:
        """The overseer has just answered (called on Zenoh's thread as each valid verdict
        arrives). A vehicle with a watchdog feeds it here; a simulator needs nothing."""

    def fault(self, reason: str) -> None:
        """Something the vehicle must not drive through (weights that failed validation):
        a real vehicle brakes until its next heartbeat; a simulator needs nothing."""

    def estop(self, reason: str = "operator") -> None:
        """Stop now and stay stopped (`lfi estop`); the truck also latches its watchdog."""
        self.stop()

    def disconnect(self) -> None:
        """Stop and release the simulator or the hardware. Idempotent."""

    @property
    @abstractmethod
    def episode(self) -> int:
        """The current episode's id (unique within a run: segment ids are built from it)."""

    scenario: str = "world"
    """Names the road (actors on the same scenario share one map drawing)."""

    def road_lines(self) -> list[np.ndarray]:
        """The road's static lines, (n, 2) arrays of x, y in metres (the frame of
        `Features.x/y`), for the map view; none where the backend knows no map."""
        return []

    def lane_changes(self) -> dict[str, int] | None:
        """This episode's lane-change commands: given ("commanded"), "completed" and "abandoned"
        (services/actor/highway.py's planner); None where the backend commands none."""
        return None

    def __enter__(self) -> Vehicle:
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()


class GymVehicle(Vehicle):
    """A simulator with the `DrivingEnv` contract (gymnasium ``reset``/``step``, the
    observation dict ``frames``/``speed``/``command``, ``info["features"]`` and
    ``info["end_reason"]``, an ``episode`` property) as a lockstep `Vehicle`."""

    def __init__(self, env, commands: tuple[str, ...], control_hz: float, realtime: bool = False, scenario: str = "sim"):
        self.env, self.commands, self.control_hz, self.realtime = env, tuple(commands), control_hz, realtime
        self.scenario = scenario
        self.frame_stack, self.frame_size = env.observation_space["frames"].shape[:2]
        self._latest: Observation | None = None
        self._closed = False

    def start_episode(self, seed: int | None = None) -> Observation:
        obs, info = self.env.reset(seed=seed)
        self._latest = self._observation(obs, info)
        return self._latest

    def get_observation(self) -> Observation:
        if self._latest is None:
            raise RuntimeError("start_episode() first")
        return self._latest

    def send_action(self, action) -> np.ndarray:
        applied = validate_action(action)
        if self._latest is None or self._latest.end_reason is not None:
            raise RuntimeError("the episode is over (or not started): start_episode() first")
        obs, _, _, _, info = self.env.step(applied)
        self._latest = self._observation(obs, info)
        return applied

    def disconnect(self) -> None:
        if not self._closed:
            self._closed = True
            self.env.close()

    @property
    def episode(self) -> int:
        return self.env.episode

    def road_lines(self) -> list[np.ndarray]:
        return self.env.road_lines()

    def lane_changes(self) -> dict[str, int] | None:
        return getattr(self.env, "lane_changes", None)

    @staticmethod
    def _observation(obs: dict, info: dict) -> Observation:
        return Observation(
            frames=obs["frames"], speed=float(obs["speed"]), command=int(obs["command"]), features=info["features"], end_reason=info.get("end_reason")
        )
