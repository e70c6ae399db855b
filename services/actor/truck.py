"""The real truck as a `Vehicle`: the backend that turns ``[steer, brake]`` into servo
pulses and camera frames into the policy's observation.

`TruckVehicle` owns the serial servo controller and the cameras (the pieces live in
`services.actor.truck_io`, where the Maestro and Arduino protocols are documented), a
`Watchdog` (services/actor/watchdog.py) that brakes the truck when the overseer falls
silent, and a dead-reckoned pose for the `Features` the overseer and the metrics read.
Its settings come from a TOML file (services/actor/truck_settings.py). Usage::

    settings = load_truck_settings("deploy/truck.toml")     # see deploy/truck.example.toml
    with TruckVehicle(settings) as truck:                    # neutral pulses, cameras, watchdog
        # the actor calls truck.heartbeat() on every verdict: it feeds the watchdog
        truck.command = "path"                               # c_t, set by the operator or the actor
        ob = truck.start_episode()
        while ob.end_reason is None:                         # "estop" or "time_limit"
            applied = truck.send_action(policy.act(ob.policy_input()))
            ob = truck.get_observation()

Safety comes first and in this order: an illegal action raises `ActionError` and
touches nothing; while the watchdog is tripped (no `feed()` for ``watchdog_s``, or a
`trip()`) or latched by `estop()`, and once the episode has ended, every
`send_action` applies brake and centred steering instead and says so in what it
returns. A trip clears at the next `feed()`; an e-stop only by `reset_estop()` or
``start_episode(clear_estop=True)``. The watchdog only watches what feeds it: feed it
from the overseer link (verdicts and heartbeats), not from the control loop.

What the truck knows of itself is estimated: its speed is the nominal cruise speed
while it drives and 0 while braked (no wheel encoder), and its pose is dead-reckoned
with highway-env's kinematic bicycle model in highway-env's frame (x along the initial
heading, y to its right, "down" on the map; headings clockwise positive). It senses
no lane and no obstacle, so the lane features are those of a straight lane centred
on it and the gaps are at their caps; a person oversees it.

Episode ids: the seed given to `start_episode`, else a counter starting at the
settings' ``first_episode``, by default the Unix time in milliseconds (and never
behind the wall clock), so a restarted actor never reuses an id.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.driving import (
    BRAKE,
    GAP_MAX_M,
    SIDE_MAX_M,
    STEER,
    TRUCK_COMMAND_NAMES,
    TRUCK_PATH,
    TTC_MAX_S,
    Features,
    validate_action,
)
from services.actor.truck_io import (
    ArduinoController,
    Camera,
    CameraError,
    FrameFuser,
    MaestroController,
    PCA9685Controller,
    ServoController,
)
from services.actor.truck_settings import SerialSettings, SteeringSettings, ThrottleSettings, TruckSettings
from services.actor.vehicle import Observation, Vehicle
from services.actor.watchdog import Watchdog

log = logging.getLogger(__name__)

BRAKED = np.array([0.0, 1.0], dtype=np.float32)
"""The action of a stopped truck: steering centred, brake on."""


# -- dead reckoning ------------------------------------------------------------------


@dataclass
class DeadReckoning:
    """The truck's pose from what it was told to do: highway-env's kinematic bicycle
    model, integrated exactly over each interval of constant speed and steering."""

    wheelbase_half: float
    """Lever arm of the bicycle model, m."""
    max_steering: float
    """Front-wheel angle at steer = ±1, rad."""
    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0
    distance: float = 0.0
    yaw_rate: float = 0.0

    def reset(self) -> None:
        self.x = self.y = self.heading = self.distance = self.yaw_rate = 0.0

    def advance(self, dt: float, speed: float, steer: float) -> None:
        """Move for `dt` seconds at `speed` m/s with `steer` in [-1, 1] held."""
        # highway-env's Vehicle.step: slip angle at the centre, heading rate v sin β / l.
        beta = math.atan(0.5 * math.tan(steer * self.max_steering))
        self.yaw_rate = speed * math.sin(beta) / self.wheelbase_half
        if dt <= 0:
            return
        course = self.heading + beta
        turn = self.yaw_rate * dt
        if abs(turn) < 1e-9:
            self.x += speed * dt * math.cos(course)
            self.y += speed * dt * math.sin(course)
        else:  # an arc of radius v / ω
            radius = speed / self.yaw_rate
            self.x += radius * (math.sin(course + turn) - math.sin(course))
            self.y -= radius * (math.cos(course + turn) - math.cos(course))
        self.heading += turn
        self.distance += speed * dt


# -- the vehicle ----------------------------------------------------------------------


def open_controller(s: SerialSettings, steering: SteeringSettings, throttle: ThrottleSettings) -> ServoController:
    """The servo controller the settings name, its port open."""
    if s.protocol == "maestro":
        return MaestroController(s.port, s.baud, steering.channel, throttle.channel, s.timeout_s)
    if s.protocol == "pca9685":
        return PCA9685Controller(s.port, s.i2c_address, steering.channel, throttle.channel)
    return ArduinoController(s.port, s.baud, s.timeout_s)


class TruckVehicle(Vehicle):
    """The real truck; see the module docstring."""

    realtime = True
    commands = TRUCK_COMMAND_NAMES

    def __init__(self, settings: TruckSettings):
        self.settings = settings
        self.control_hz, self.frame_size, self.frame_stack = settings.control_hz, settings.frame_size, settings.frame_stack
        self.watchdog = Watchdog(settings.watchdog_s, self._brake_for)
        self.watchdog_s = settings.watchdog_s
        """Fed by `heartbeat()` (the overseer link); tripped by `fault()`, latched by `estop()`."""
        self._fuser = FrameFuser(settings.frame_size, settings.frame_stack)
        m = settings.motion
        self._reckoning = DeadReckoning(m.wheelbase / 2, m.max_steering)
        self._io = threading.Lock()  # decide-and-write is atomic against the watchdog's brake
        self._controller: ServoController | None = None
        self._cameras: list[Camera] = []
        self._command = TRUCK_PATH
        self._applied = BRAKED.copy()
        self._episode = -1
        self._next_episode = settings.first_episode
        self._started_at: float | None = None
        self._last_update = 0.0
        self._steps = 0
        self._ended = False

    # -- lifecycle --------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the controller (centre and neutral first), then the cameras, then watch."""
        if self._controller is not None:
            return
        s = self.settings
        controller = open_controller(s.serial, s.steering, s.throttle)
        try:
            if s.serial.settle_s > 0:
                time.sleep(s.serial.settle_s)
            # ESCs arm only on a neutral pulse: send it before anything else.
            controller.set_targets(s.steering.centre_us, s.throttle.neutral_us)
            self._cameras = self._open_cameras()
        except BaseException:
            controller.close()
            raise
        self._controller = controller
        self.watchdog.start()
        log.info("truck connected: %s on %s, %d camera(s), watchdog %.2f s", s.serial.protocol, s.serial.port, len(self._cameras), s.watchdog_s)

    def disconnect(self) -> None:
        """Brake, stop watching, close the cameras and the port. Idempotent."""
        if self._controller is None:
            return
        try:
            self.stop()
        except Exception:  # still release everything: the controller may be unplugged
            log.exception("truck: the last brake failed")
        self.watchdog.stop()
        for camera in self._cameras:
            try:
                camera.close()
            except Exception:
                log.exception("truck: closing a camera failed")
        with self._io:
            controller, self._controller = self._controller, None
        self._cameras = []
        controller.close()
        log.info("truck disconnected")

    # -- episodes -----------------------------------------------------------------------------
    def start_episode(self, seed: int | None = None, *, clear_estop: bool = False) -> Observation:
        """Begin an episode standing braked; an e-stop stays latched unless `clear_estop`."""
        self._require_connected()
        if seed is not None and seed < 0:
            raise ValueError(f"episode seed must be >= 0, got {seed}")
        if clear_estop:
            self.watchdog.reset()
        self._episode = seed if seed is not None else self._take_episode_id()
        with self._io:
            self._apply(BRAKED)
            self._reckoning.reset()
            self._started_at = self._last_update = time.monotonic()
            self._steps, self._ended = 0, False
        self._fuser.reset()
        log.info("truck: episode %d starts (command %s)", self._episode, self.commands[self._command])
        return self.get_observation()

    def get_observation(self) -> Observation:
        """Grab every camera now and report the estimated state."""
        self._require_episode()
        stacked = self._fuser.push(self._grab_frames())
        with self._io:
            now = time.monotonic()
            self._advance(now)
            reason = self._end_reason(now)
            if reason is not None and not self._ended:
                self._ended = True  # an ended episode leaves the truck braked
                self._apply(BRAKED)
            features = self._features(now)
        return Observation(frames=stacked, speed=features.speed, command=features.command, features=features, end_reason=reason)

    def send_action(self, action) -> np.ndarray:
        """Write ``[steer, brake]`` to the servos, or brake and centre if the watchdog is
        tripped, the e-stop latched or the episode over; returns what was applied."""
        applied = validate_action(action)
        self._require_episode()
        with self._io:
            if self.watchdog.tripped or self._end_reason(time.monotonic()) is not None:
                applied = BRAKED.copy()
            self._apply(applied)
            self._steps += 1
        return applied.copy()

    def stop(self) -> None:
        """Brake and centre the steering now."""
        with self._io:
            self._apply(BRAKED)

    # -- the operator's side ----------------------------------------------------------------
    @property
    def command(self) -> int:
        """c_t, the command shown to the policy (an index into `commands`)."""
        return self._command

    @command.setter
    def command(self, value: int | str) -> None:
        index = self.commands.index(value) if isinstance(value, str) and value in self.commands else value
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(self.commands):
            raise ValueError(f"command must be one of {self.commands} or an index into them, got {value!r}")
        self._command = index

    def heartbeat(self) -> None:
        """A verdict arrived: the watchdog is fed."""
        self.watchdog.feed()

    def fault(self, reason: str) -> None:
        """Brake until the next heartbeat."""
        self.watchdog.trip(reason)

    def estop(self, reason: str = "operator") -> None:
        """Brake now and latch: the episode ends ("estop") until `reset_estop()`."""
        self.watchdog.estop(reason)

    def reset_estop(self) -> None:
        self.watchdog.reset()

    @property
    def episode(self) -> int:
        return self._episode

    @property
    def applied(self) -> np.ndarray:
        """The action the servos hold now."""
        with self._io:
            return self._applied.copy()

    # -- internals ----------------------------------------------------------------------------
    def _open_cameras(self) -> list[Camera]:
        cameras: list[Camera] = []
        try:
            for c in self.settings.cameras:
                cameras.append(c.open())
        except BaseException:
            for camera in cameras:
                camera.close()
            raise
        return cameras

    def _grab_frames(self) -> list[np.ndarray]:
        try:
            return [camera.read() for camera in self._cameras]
        except CameraError as e:
            self.watchdog.trip(f"camera failed: {e}")  # blind: stand still before anyone sees the error
            raise

    def _take_episode_id(self) -> int:
        wall_ms = time.time_ns() // 1_000_000
        candidate = self._next_episode if self._next_episode is not None else wall_ms
        episode = max(candidate, self._episode + 1)
        self._next_episode = episode + 1 if self.settings.first_episode is not None else None
        return episode

    def _brake_for(self, reason: str) -> None:
        """The watchdog's brake."""
        with self._io:
            self._apply(BRAKED)

    def _apply(self, action: np.ndarray) -> None:
        """Write `action`'s pulses (caller holds `_io`); the pose first catches up with the old one."""
        if self._controller is None:
            return
        if self._started_at is not None:
            self._advance(time.monotonic())
        s = self.settings
        self._controller.set_targets(s.steering.pulse(float(action[STEER])), s.throttle.pulse(bool(action[BRAKE] >= 0.5)))
        self._applied = np.asarray(action, dtype=np.float32).copy()

    def _speed(self) -> float:
        return 0.0 if self._applied[BRAKE] >= 0.5 else self.settings.motion.cruise_speed

    def _advance(self, now: float) -> None:
        self._reckoning.advance(now - self._last_update, self._speed(), float(self._applied[STEER]))
        self._last_update = now

    def _end_reason(self, now: float) -> str | None:
        assert self._started_at is not None, "an episode has started"
        if self.watchdog.estopped:
            return "estop"
        if now - self._started_at >= self.settings.episode_seconds:
            return "time_limit"
        return None

    def _features(self, now: float) -> Features:
        assert self._started_at is not None, "an episode has started"
        r, m = self._reckoning, self.settings.motion
        return Features(
            step=self._steps,
            sim_time=now - self._started_at,
            distance=r.distance,
            speed=self._speed(),
            command=self._command,
            lateral_offset=0.0,
            heading_error=0.0,
            lane_width=m.lane_width,
            corridor_lo=-m.lane_width / 2,
            corridor_hi=m.lane_width / 2,
            curvature=0.0,
            gap=GAP_MAX_M,
            ttc=TTC_MAX_S,
            clear_left=SIDE_MAX_M,
            clear_right=SIDE_MAX_M,
            on_road=True,
            crashed=False,
            x=r.x,
            y=r.y,
            heading=r.heading,
            yaw_rate=r.yaw_rate,
            target_speed=m.cruise_speed,
            max_steering=m.max_steering,
            wheelbase_half=r.wheelbase_half,
        )

    def _require_connected(self) -> None:
        if self._controller is None:
            raise RuntimeError("the truck is not connected: connect() first (or use it as a context manager)")

    def _require_episode(self) -> None:
        self._require_connected()
        if self._started_at is None:
            raise RuntimeError("no episode: start_episode() first")
