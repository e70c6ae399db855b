"""The driving world: a gymnasium environment over highway-env that shows the agent
what the paper's car sees and accepts what it does.

`DrivingEnv` owns the simulator, the frame stack, the speed controller and the
route/command planner. The agent's observation is camera-like only (a stack of
grayscale frames of the ego-centred view, the ego speed and the command c_t);
everything privileged (lane geometry, gaps, time-to-collision) is returned in
``info["features"]`` for the overseer and the metrics, never in the observation.

Usage::

    env = DrivingEnv(WorldSettings(scenario="racetrack", seed=3))
    obs, info = env.reset()
    while True:
        obs, _, terminated, truncated, info = env.step(np.array([steer, brake]))
        if terminated or truncated:
            print(info["end_reason"]); break
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import MutableMapping
from dataclasses import dataclass
from typing import Any

# SDL (under pygame, under highway-env) otherwise turns SIGINT/SIGTERM into a quit
# event nobody reads, and the process ignores TERM.
os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")

import gymnasium as gym
import highway_env  # noqa: F401  (registers the highway-env scenarios with gymnasium)
import numpy as np

from common.driving import (
    COMMAND_FOLLOW,
    COMMAND_LEFT,
    COMMAND_NAMES,
    COMMAND_RIGHT,
    GAP_MAX_M,
    SIDE_MAX_M,
    TTC_MAX_S,
    Features,
    validate_action,
    wrap_angle,
)
from common.world import WorldSettings
from services.actor.simulated import FrameStack, action_space, episode_end, observation_space

# A vehicle counts as "alongside" when its centre is this close along the lane, m,
ALONGSIDE_M = 10.0
# now or, during a lane change, at any moment of the next SIDE_LOOKAHEAD_S at today's
# speeds: a car closing in from behind in the lane the ego is changing into (the ego
# braking through the change) is alongside before the overseer's delay and the
# expert's recovery have passed, s. While following its lane the car has no business
# beside it, and a look-ahead there would only hold off the hand-back.
SIDE_LOOKAHEAD_S = 1.5
# Spacing of the points that draw a curved lane's lines on the map, m.
ROAD_SAMPLE_M = 2.0
# How far ahead the lane's curvature is averaged, in seconds of travel.
CURVATURE_PREVIEW_S = 0.1

ENV_IDS = {"highway": "highway-v0", "racetrack": "racetrack-v0"}
"""The highway-env environment of each scenario (`common.world.SCENARIOS`)."""
LANE_CHANGE_OUTCOMES = ("commanded", "completed", "abandoned")
"""What `DrivingEnv.lane_changes` counts."""


@dataclass
class _Route:
    """The planner's state: which lane the command refers to and since when."""

    target_lane: int
    command: int = COMMAND_FOLLOW
    source_lane: int = 0
    command_since: float = 0.0
    next_change_at: float = 0.0


def open_headless_display(environ: MutableMapping[str, str] | None = None) -> None:
    """On Linux with no screen, SDL probes Wayland first and prints "error: XDG_RUNTIME_DIR is
    invalid" before it falls back to its offscreen driver: open that driver directly, once per
    process. SDL_VIDEODRIVER is set only while it opens, so nothing else sees it changed."""
    env = os.environ if environ is None else environ
    if not sys.platform.startswith("linux") or env.get("DISPLAY") or env.get("WAYLAND_DISPLAY") or env.get("SDL_VIDEODRIVER"):
        return
    import pygame

    if pygame.display.get_init():
        return
    env["SDL_VIDEODRIVER"] = "offscreen"
    try:
        pygame.display.init()
    finally:
        del env["SDL_VIDEODRIVER"]


class DrivingEnv(gym.Env):
    """Camera-to-control driving over highway-env; see the module docstring."""

    metadata = {"render_modes": []}

    def __init__(self, settings: WorldSettings | None = None):
        # An all-zeros camera is a silent failure; refuse it loudly.
        if os.environ.get("SDL_VIDEODRIVER") == "dummy":
            raise RuntimeError("SDL_VIDEODRIVER=dummy makes highway-env frames all zeros; unset it or use 'offscreen'")
        open_headless_display()
        self.settings = (settings or WorldSettings()).resolved()
        s = self.settings
        self.observation_space = observation_space(s.frame_stack, s.frame_size, len(COMMAND_NAMES))
        self.action_space = action_space()
        # Any: highway-env is untyped, and gymnasium types `unwrapped` as a plain Env (no road, no vehicle).
        self._env: Any = gym.make(ENV_IDS[s.scenario], config=self._highway_config())
        self._frames = FrameStack(s.frame_stack)
        self._episode = -1
        self._episode_seed = -1
        self._rng = np.random.default_rng(s.seed)
        self._route = _Route(target_lane=0)
        self._time = 0.0
        self._distance = 0.0
        self._steps = 0
        self._yaw_rate = 0.0
        self._lane_changes = dict.fromkeys(LANE_CHANGE_OUTCOMES, 0)

    # -- gymnasium API -------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._episode += 1
        seed = self.settings.seed + self._episode if seed is None else seed
        self._episode_seed = seed
        super().reset(seed=seed)
        self._rng = np.random.default_rng(seed)
        frame, _ = self._env.reset(seed=seed)
        self._frames.reset()
        self._frames.push(self._camera(frame[0]))
        self._time = 0.0
        self._distance = 0.0
        self._steps = 0
        self._yaw_rate = 0.0
        self._lane_changes = dict.fromkeys(LANE_CHANGE_OUTCOMES, 0)
        lane = self._ego.lane_index[2]
        self._route = _Route(target_lane=lane, source_lane=lane, next_change_at=self._next_change_wait())
        features = self._features()
        return self._observation(features), {"features": features, "end_reason": None}

    def step(self, action):
        action = validate_action(action)
        ego = self._ego
        before = np.array(ego.position, dtype=float)
        heading_before = float(ego.heading)
        accel = self._speed_control(float(ego.speed), brake=action[1] >= 0.5)
        normalized = np.array([accel / 5.0, action[0] * self.settings.max_steering / (math.pi / 4)])
        frame, _, _, _, _ = self._env.step(normalized)
        self._frames.push(self._camera(frame[0]))
        self._time += self.settings.dt
        self._steps += 1
        self._distance += float(np.linalg.norm(np.asarray(ego.position) - before))
        self._yaw_rate = wrap_angle(float(ego.heading) - heading_before) / self.settings.dt
        self._plan()
        features = self._features()
        end_reason, terminated, truncated = episode_end(features, self._time, self.settings.episode_seconds)
        return self._observation(features), 0.0, terminated, truncated, {"features": features, "end_reason": end_reason}

    def close(self):
        self._env.close()

    # -- what the world exposes --------------------------------------------------------
    @property
    def episode(self) -> int:
        """The current episode's id: the seed it was reset with.

        Seeds identify episodes across restarts and iterations (segment ids are built
        from them), so give each actor and each iteration its own range of seeds."""
        return self._episode_seed

    @property
    def lane_changes(self) -> dict[str, int]:
        """The planner's lane-change commands this episode: how many were given, and how many of them
        the car completed (reached the target lane's centre) or abandoned (`lane_change_timeout_s` passed)."""
        return dict(self._lane_changes)

    @property
    def ego_position(self) -> tuple[float, float]:
        """World position of the ego vehicle, metres."""
        x, y = self._ego.position
        return float(x), float(y)

    def road_lines(self) -> list[np.ndarray]:
        """The painted lines of the road, (n, 2) arrays of world x, y in metres (the map
        frame of `Features.x/y`): each lane's marked edges, straight lanes as their end
        points, curves sampled every `ROAD_SAMPLE_M`."""
        lines = []
        for lane in self._env.unwrapped.road.network.lanes_list():
            straight = type(lane).__name__ == "StraightLane"
            along = np.array([0.0, lane.length]) if straight else np.linspace(0.0, lane.length, max(2, int(lane.length / ROAD_SAMPLE_M) + 1))
            for side, line_type in zip((-1, 1), lane.line_types):
                if line_type == 0:  # LineType.NONE: nothing painted there
                    continue
                points = [lane.position(s_, side * lane.width_at(s_) / 2) for s_ in along]
                lines.append(np.asarray(points, dtype=np.float32))
        return lines

    # -- internals -------------------------------------------------------------------
    @property
    def _ego(self):
        return self._env.unwrapped.vehicle

    def _highway_config(self) -> dict:
        s = self.settings
        along, across = s.supersampling
        config = {
            "observation": {
                "type": "GrayscaleObservation",
                # Drawn at render_scaling, then averaged down to frame_size × frame_size (`_camera`).
                "observation_shape": (s.frame_size * along, s.frame_size * across),
                "stack_size": 1,
                "weights": [0.2989, 0.5870, 0.1140],
                "scaling": s.render_scaling,
                "centering_position": [s.ego_at, 0.5],
            },
            "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True},
            "policy_frequency": s.policy_hz,
            "simulation_frequency": s.simulation_hz,
            "duration": s.episode_seconds * 10,  # we truncate ourselves
            "offscreen_rendering": True,
        }
        if s.scenario == "highway":
            config.update(lanes_count=s.lanes, vehicles_count=s.traffic, vehicles_density=1.0)
        else:
            config.update(other_vehicles=s.traffic)
        return config

    def _camera(self, rendered: np.ndarray) -> np.ndarray:
        """The frame from the rendered grayscale image [along, across]: each block of
        `WorldSettings.supersampling` pixels averaged into one (anti-aliasing), rounded to uint8."""
        along, across = self.settings.supersampling
        if along == across == 1:
            return rendered
        n = self.settings.frame_size
        blocks = rendered.reshape(n, along, n, across).astype(np.float32)
        return np.rint(blocks.mean(axis=(1, 3))).astype(np.uint8)

    def _speed_control(self, speed: float, brake: bool) -> float:
        """Acceleration: a P controller on the target speed, or a full stop when braking."""
        s = self.settings
        assert s.target_speed is not None, "resolved() sets it"
        if brake:
            return -min(s.brake_decel, max(speed, 0.0) / s.dt)
        return float(np.clip(s.speed_gain * (s.target_speed - speed), -5.0, 5.0))

    def _next_change_wait(self) -> float:
        lo, hi = self.settings.lane_change_every_s
        return self._time + float(self._rng.uniform(lo, hi))

    def _commanded_lane(self):
        """The lane the command refers to, on the road segment the ego is on."""
        _from, _to, _ = self._ego.lane_index
        return self._env.unwrapped.road.network.get_lane((_from, _to, self._route.target_lane))

    def _plan(self) -> None:
        """The route planner: random lane changes on the highway, follow elsewhere."""
        if self.settings.scenario != "highway":
            return
        route, ego = self._route, self._ego
        if route.command != COMMAND_FOLLOW:
            lane = self._commanded_lane()
            lateral = lane.local_coordinates(ego.position)[1]
            done = abs(lateral) < 0.5
            if done or self._time - route.command_since > self.settings.lane_change_timeout_s:
                self._lane_changes["completed" if done else "abandoned"] += 1
                if not done:  # abandoned: follow whatever lane the car is in now
                    route.target_lane = ego.lane_index[2]
                route.command = COMMAND_FOLLOW
                route.next_change_at = self._next_change_wait()
            return
        if self._time < route.next_change_at:
            return
        current = ego.lane_index[2]
        choices = [(COMMAND_LEFT, current - 1), (COMMAND_RIGHT, current + 1)]
        choices = [(c, lane) for c, lane in choices if 0 <= lane < self.settings.lanes and self._lane_clear(lane)]
        if not choices:
            route.next_change_at = self._time + 1.0
            return
        command, lane = choices[int(self._rng.integers(len(choices)))]
        route.command, route.source_lane, route.target_lane = command, current, lane
        route.command_since = self._time
        self._lane_changes["commanded"] += 1

    def _lane_clear(self, lane_id: int) -> bool:
        ego = self._ego
        _from, _to, _ = ego.lane_index
        front, rear = self._env.unwrapped.road.neighbour_vehicles(ego, (_from, _to, lane_id))
        lane = self._env.unwrapped.road.network.get_lane((_from, _to, lane_id))
        s = lane.local_coordinates(ego.position)[0]
        gap = self.settings.min_lane_change_gap_m
        return not any(other is not None and abs(lane.local_coordinates(other.position)[0] - s) < gap for other in (front, rear))

    def _gap_ahead(self, lane_index) -> tuple[float, float]:
        """Bumper-to-bumper gap (m) and time-to-collision (s) to the vehicle ahead in a lane."""
        ego = self._ego
        front, _ = self._env.unwrapped.road.neighbour_vehicles(ego, lane_index)
        if front is None:
            return GAP_MAX_M, TTC_MAX_S
        lane = self._env.unwrapped.road.network.get_lane(lane_index)
        gap = lane.local_coordinates(front.position)[0] - lane.local_coordinates(ego.position)[0]
        gap -= (front.LENGTH + ego.LENGTH) / 2
        # Along-lane speeds: what closes the gap.
        heading = lane.heading_at(lane.local_coordinates(ego.position)[0])
        closing = ego.speed * math.cos(ego.heading - heading) - front.speed * math.cos(front.heading - heading)
        gap = float(np.clip(gap, 0.0, GAP_MAX_M)) if gap > 0 else 0.0
        ttc = gap / closing if closing > 1e-6 else TTC_MAX_S
        return gap, float(min(ttc, TTC_MAX_S))

    def _side_clearance(self, look_ahead_s: float = 0.0) -> tuple[float, float]:
        """Side gaps (m) to the nearest vehicles alongside (now or within `look_ahead_s`), left and right,
        in the ego lane's frame."""
        ego = self._ego
        lane = self._env.unwrapped.road.network.get_lane(ego.lane_index)
        s_ego, d_ego = lane.local_coordinates(ego.position)
        heading = lane.heading_at(s_ego)
        v_ego = ego.speed * math.cos(ego.heading - heading)
        left = right = SIDE_MAX_M
        for other in self._env.unwrapped.road.vehicles:
            if other is ego:
                continue
            s_other, d_other = lane.local_coordinates(other.position)
            closing = other.speed * math.cos(other.heading - heading) - v_ego
            if closest_approach(s_other - s_ego, closing, look_ahead_s) > ALONGSIDE_M:
                continue
            side_gap = abs(d_other - d_ego) - (ego.WIDTH + other.WIDTH) / 2
            if d_other > d_ego:
                right = min(right, side_gap)
            else:
                left = min(left, side_gap)
        return float(max(left, 0.0)), float(max(right, 0.0))

    def _features(self) -> Features:
        ego, route, s = self._ego, self._route, self.settings
        lane = self._commanded_lane()
        longitudinal, lateral = lane.local_coordinates(ego.position)
        lane_heading = lane.heading_at(longitudinal)
        preview = max(1.0, float(ego.speed) * CURVATURE_PREVIEW_S)
        turn = wrap_angle(lane.heading_at(longitudinal + preview) - lane_heading)
        # The corridor the car may use: the commanded lane, plus the lane it is
        # leaving while a lane change is under way (lateral coordinates grow rightwards).
        half = lane.width_at(longitudinal) / 2
        lo, hi = -half, half
        if route.command == COMMAND_LEFT:
            hi += 2 * half
        elif route.command == COMMAND_RIGHT:
            lo -= 2 * half
        gap, ttc = self._gap_ahead(ego.lane_index)
        if route.command != COMMAND_FOLLOW:
            _from, _to, _ = ego.lane_index
            gap2, ttc2 = self._gap_ahead((_from, _to, route.target_lane))
            gap, ttc = min(gap, gap2), min(ttc, ttc2)
        clear_left, clear_right = self._side_clearance(0.0 if route.command == COMMAND_FOLLOW else SIDE_LOOKAHEAD_S)
        assert s.target_speed is not None and s.max_steering is not None, "resolved() sets them"
        return Features(
            step=self._steps,
            sim_time=self._time,
            distance=self._distance,
            speed=float(ego.speed),
            command=route.command,
            lateral_offset=float(lateral),
            heading_error=float(wrap_angle(ego.heading - lane_heading)),
            lane_width=float(2 * half),
            corridor_lo=float(lo),
            corridor_hi=float(hi),
            curvature=float(turn / preview),
            gap=gap,
            ttc=ttc,
            clear_left=clear_left,
            clear_right=clear_right,
            on_road=bool(ego.on_road),
            crashed=bool(ego.crashed),
            x=float(ego.position[0]),
            y=float(ego.position[1]),
            heading=float(ego.heading),
            yaw_rate=float(self._yaw_rate),
            target_speed=float(s.target_speed),
            max_steering=float(s.max_steering),
            wheelbase_half=float(ego.LENGTH / 2),
        )

    def _observation(self, features: Features) -> dict:
        return {
            "frames": self._frames.array(),
            "speed": np.float32(features.speed),
            "command": int(features.command),
        }


def closest_approach(ahead: float, closing: float, horizon_s: float) -> float:
    """The smallest along-lane distance |ahead + closing·t| over t in [0, horizon_s], m: `ahead` is how far
    the other vehicle is ahead (negative: behind), `closing` its along-lane speed minus the ego's."""
    later = ahead + closing * horizon_s
    if ahead * later <= 0:
        return 0.0
    return min(abs(ahead), abs(later))


def highway_vehicle(world: WorldSettings, realtime: bool = False):
    """The highway-env world as a `Vehicle` (lockstep unless paced by the wall clock)."""
    from services.actor.vehicle import GymVehicle

    env = DrivingEnv(world)
    return GymVehicle(env, COMMAND_NAMES, env.settings.policy_hz, realtime=realtime, scenario=env.settings.scenario)
