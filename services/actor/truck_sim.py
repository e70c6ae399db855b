"""The simulated truck: pybullet's 1/10-scale racecar on a marked footpath among
pedestrians, as a gymnasium environment with the same contract as `DrivingEnv`.

`TruckSimEnv` owns one headless pybullet client (its own, so several environments
share a process without touching each other), the path's bodies and painted lines
(its geometry: services/actor/truck_path.py), the pedestrians' bodies (how they walk:
services/actor/truck_pedestrians.py), the speed controller and the ego camera. The episode's
command c_t is one of the truck's four scenarios (`common.driving.TRUCK_COMMAND_NAMES`)
and stays constant through the episode: ``path`` (nobody in the way), ``pedestrian``
(a person walks ahead along the path, slower than the truck, sometimes pausing; the
truck follows at a distance), ``confront`` (people walk along the path towards the
truck in the left half; the truck keeps to the right half) and ``cross`` (people wait
beside the path and cross it in front of the truck). The observation is camera-like
only (stacked grayscale frames from a camera on the truck's nose, the speed, the
command); the privileged `Features` the overseer and the expert read are in
``info["features"]``.

Usage::

    env = TruckSimEnv(TruckSimSettings(scenario="mixed", seed=3))
    obs, info = env.reset()
    while True:
        obs, _, terminated, truncated, info = env.step(np.array([steer, brake]))
        if terminated or truncated:
            print(info["end_reason"]); break
    env.close()

Frames and signs. pybullet's world is right-handed with z up, so its angles grow
counter-clockwise seen from above. `Features` (and `road_lines`) use highway-env's convention instead: the
world mirrored in y (``x = x_bullet``, ``y = -y_bullet``), so headings, heading errors,
yaw rates and curvatures are positive clockwise seen from above, i.e. turning right;
the lateral offset grows to the right of the direction of travel; steer +1 is full
right. The path is driven in the direction of increasing arc length; the truck's
reference point is the middle of its wheelbase (the bicycle model's centre).
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pybullet
import pybullet_data
from pybullet_utils import bullet_client

from common.driving import PEDESTRIAN_GAP_MAX_M as GAP_MAX_M  # the truck's scale
from common.driving import (
    SIDE_MAX_M,
    TRUCK_COMMAND_NAMES,
    TRUCK_CONFRONT,
    TRUCK_PATH,
    TRUCK_PEDESTRIAN,
    TTC_MAX_S,
    Features,
    validate_action,
    wrap_angle,
)
from services.actor.simulated import FrameStack, action_space, episode_end, observation_space
from services.actor.truck_path import Path, band_mesh, join_meshes, loop_shape
from services.actor.truck_pedestrians import Crowd, Walker
from services.actor.truck_sim_settings import TruckSimSettings

# A pedestrian counts as alongside while it is this close to the truck's body along the path, m.
ALONGSIDE_M = 0.5
# A pedestrian is in the way when its body comes this close sideways to the truck's, m.
WAY_MARGIN_M = 0.1
# Sideways motion counts towards "in the way" this far ahead in time, s.
WAY_HORIZON_S = 2.0
# The truck's own sideways motion counts this far ahead in time, s.
TRUCK_SWEEP_S = 1.0
# How far ahead the path's curvature is measured: this many seconds of travel, at least the minimum, m.
CURVATURE_PREVIEW_S = 0.1
CURVATURE_PREVIEW_MIN_M = 0.3
# The path's paint is sampled more coarsely than the path (fewer triangles to render), m.
PAINT_SPACING_M = 0.25
LINE_WIDTH_M = 0.06
DASH_M = 0.3

# The racecar of pybullet_data (racecar.urdf), measured from its meshes, in metres from
# the rear axle: wheels from -0.052 to 0.377, the camera bracket to 0.407, ±0.147 wide.
WHEELBASE_M = 0.325
FRONT_M = 0.245
"""Front bumper ahead of the wheelbase's middle."""
REAR_M = 0.215
"""Rear bumper behind the wheelbase's middle."""
HALF_WIDTH_M = 0.15
WHEEL_RADIUS_M = 0.051
"""Rolling radius (the mesh's 0.05 m plus its sink into the ground)."""
TRACK_M = 0.2
"""Distance between the left and right wheels' centres."""
STEERING_JOINTS = ("left_steering_hinge_joint", "right_steering_hinge_joint")
DRIVEN_JOINTS = ("left_rear_wheel_joint", "right_rear_wheel_joint")
GROUND_FRICTION = 1.0
"""Lateral friction of the floor (pybullet's plane.urdf uses 1; at the default 0.5 the truck understeers badly)."""

FOLLOW_CORRIDOR_M = 0.4
"""pedestrian: the truck's centre stays this close to the path's centre, where the person walks."""
PARKED_Z_M = -5.0
"""Pedestrians not in play wait out of sight below the ground."""

# Colours (RGBA): the ground, the path's surface, its edge lines and dashed centre line,
# and the pedestrians' clothes (gray levels apart, since the camera sees in gray).
_GROUND = (0.28, 0.36, 0.24, 1.0)
_SURFACE = (0.55, 0.55, 0.53, 1.0)
_EDGE = (0.97, 0.97, 0.97, 1.0)
_DASH = (0.95, 0.82, 0.25, 1.0)
_CLOTHES = ((0.15, 0.15, 0.35, 1.0), (0.5, 0.1, 0.1, 1.0), (0.12, 0.12, 0.12, 1.0), (0.2, 0.35, 0.15, 1.0))
_SKIN = (0.85, 0.68, 0.55, 1.0)
_GRAY = np.array([0.2989, 0.5870, 0.1140], np.float32)


# -- the world -----------------------------------------------------------------------------


class TruckSimEnv(gym.Env):
    """The pybullet truck among pedestrians; see the module docstring."""

    metadata = {"render_modes": []}

    def __init__(self, settings: TruckSimSettings | None = None):
        self.settings = (settings or TruckSimSettings()).resolved()
        s = self.settings
        self.observation_space = observation_space(s.frame_stack, s.frame_size, len(TRUCK_COMMAND_NAMES))
        self.action_space = action_space()
        self._track = Path(loop_shape(s.track, s.loop_radius, s.min_bend_radius), s.path_width)
        self._client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        self._client.setAdditionalSearchPath(pybullet_data.getDataPath())
        self._projection = self._client.computeProjectionMatrixFOV(s.camera_fov_deg, 1.0, 0.05, 40.0)
        self._frames = FrameStack(s.frame_stack)
        self._episode = -1
        self._episode_seed = -1
        self._closed = False
        self._path = self._track
        self._command = TRUCK_PATH
        self._crowd: Crowd | None = None
        self._car = -1
        self._steering: list[int] = []
        self._wheels: list[int] = []
        self._driven: list[int] = []
        self._hinge = 0.0
        self._v_command = 0.0
        self._s = 0.0
        self._d = 0.0
        self._time = 0.0
        self._distance = 0.0
        self._steps = 0
        self._yaw_rate = 0.0
        self._crashed = False

    # -- gymnasium API -----------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._episode += 1
        seed = self.settings.seed + self._episode if seed is None else seed
        self._episode_seed = seed
        super().reset(seed=seed)
        rng = np.random.default_rng(seed)
        self._command = self.settings.command_for(seed)
        # Each episode drives the loop one way or the other, from anywhere on it.
        self._path = self._track if rng.random() < 0.5 else self._track.reversed()
        self._s = float(rng.uniform(0.0, self._path.length))
        self._build_world(rng)
        self._place_truck()
        self.crowd.start(self._s)
        self._place_walkers()
        self._time, self._distance, self._steps, self._yaw_rate, self._crashed = 0.0, 0.0, 0, 0.0, False
        self._frames.reset()
        self._frames.push(self._render())
        features = self._features()
        return self._observation(features), {"features": features, "end_reason": None}

    def step(self, action):
        action = validate_action(action)
        if self._crowd is None:
            raise RuntimeError("reset() first")
        s = self.settings
        (x0, y0), yaw0 = self._truck_pose()
        self._apply_steering(float(action[0]))
        self._crowd.plan(self._time, self._s)
        h = 1.0 / s.physics_hz
        for _ in range(s.substeps):
            self._speed_control(brake=action[1] >= 0.5, h=h)
            self._crowd.move(h)
            self._client.stepSimulation()
            self._crashed = self._crashed or self._touching_walker()
        self._place_walkers()
        (x1, y1), yaw1 = self._truck_pose()
        self._time += s.dt
        self._steps += 1
        self._distance += math.hypot(x1 - x0, y1 - y0)
        self._yaw_rate = -wrap_angle(yaw1 - yaw0) / s.dt  # clockwise positive
        self._s, self._d = self._path.locate(x1, y1, self._s)
        self._frames.push(self._render())
        features = self._features()
        end_reason, terminated, truncated = episode_end(features, self._time, s.episode_seconds)
        return self._observation(features), 0.0, terminated, truncated, {"features": features, "end_reason": end_reason}

    def close(self):
        if not self._closed:
            self._closed = True
            self._client.disconnect()

    # -- what the world exposes ------------------------------------------------------------
    @property
    def episode(self) -> int:
        """The current episode's id: the seed it was reset with (see `DrivingEnv.episode`)."""
        return self._episode_seed

    @property
    def command(self) -> int:
        """The current episode's command (its scenario)."""
        return self._command

    @property
    def road_name(self) -> str:
        """Names the map: every environment on the same track draws the same lines."""
        return f"truck-track-{self.settings.track}"

    @property
    def ego_position(self) -> tuple[float, float]:
        """Position of the truck (middle of its wheelbase) in the frame of `Features.x/y`, m."""
        (x, y), _ = self._truck_pose()
        return float(x), float(-y)

    def road_lines(self) -> list[np.ndarray]:
        """The path's painted lines (left edge, centre, right edge) as closed (n, 2) float32
        arrays of x, y in metres, in the frame of `Features.x/y` (pybullet's y mirrored).
        They do not depend on the episode: one track, one map."""
        return [(line * np.array([1.0, -1.0])).astype(np.float32) for line in self._track.lines().values()]

    # -- building the world -------------------------------------------------------------------
    def _build_world(self, rng: np.random.Generator) -> None:
        """A fresh simulation per episode, so an episode depends on its seed alone."""
        c = self._client
        c.resetSimulation()
        c.setGravity(0, 0, -9.81)
        c.setTimeStep(1.0 / self.settings.physics_hz)
        ground = c.createCollisionShape(pybullet.GEOM_PLANE)
        floor = c.createMultiBody(baseMass=0, baseCollisionShapeIndex=ground, baseVisualShapeIndex=self._ground_visual())
        c.changeDynamics(floor, -1, lateralFriction=GROUND_FRICTION)
        self._paint_path()
        # The camera rides on the nose, in front of every link: the car's visuals would
        # only cost render time (~3.7 ms against ~1 ms per frame).
        self._car = c.loadURDF("racecar/racecar.urdf", [0, 0, 0.05], flags=pybullet.URDF_IGNORE_VISUAL_SHAPES)
        joints = {c.getJointInfo(self._car, j)[1].decode(): j for j in range(c.getNumJoints(self._car))}
        self._steering = [joints[n] for n in STEERING_JOINTS]
        self._wheels = [j for n, j in joints.items() if n.endswith("wheel_joint")]
        self._driven = [joints[n] for n in DRIVEN_JOINTS]
        for j in joints.values():  # no joint motor but ours: the front wheels roll freely
            c.setJointMotorControl2(self._car, j, pybullet.VELOCITY_CONTROL, targetVelocity=0, force=0)
        pool = 2 if self._command == TRUCK_CONFRONT else 1
        walkers = [Walker(body=self._walker_body(rng)) for _ in range(pool)]
        self._crowd = Crowd(self._command, self.settings, rng, walkers, FRONT_M, REAR_M)

    def _ground_visual(self) -> int:
        half = 60.0
        corners = [[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]]
        return self._client.createVisualShape(pybullet.GEOM_MESH, vertices=corners, indices=[0, 1, 2, 0, 2, 3], rgbaColor=_GROUND)

    def _paint_path(self) -> None:
        """The path's surface, its two edge lines and its dashed centre line: one flat
        mesh per colour (TinyRenderer's cost grows with bodies and triangles, not pixels)."""
        path = self._track
        step = max(1, round(PAINT_SPACING_M / path.spacing))
        xy, yaw = np.vstack([path.xy[::step], path.xy[:1]]), np.append(path.yaw[::step], path.yaw[0])
        self._mesh(*band_mesh(xy, yaw, -path.width / 2, path.width / 2, 0.004), _SURFACE)
        inner = path.width / 2 - LINE_WIDTH_M
        left, right = band_mesh(xy, yaw, -path.width / 2, -inner, 0.008), band_mesh(xy, yaw, inner, path.width / 2, 0.008)
        self._mesh(*join_meshes([left, right]), _EDGE)
        # Dashes DASH_M long every 2 DASH_M: the one thing on the ground that shows speed.
        per_dash = max(1, round(DASH_M / path.spacing))
        dashes = [
            band_mesh(path.xy[i : i + per_dash + 1 : per_dash], path.yaw[i : i + per_dash + 1 : per_dash], -LINE_WIDTH_M / 2, LINE_WIDTH_M / 2, 0.008)
            for i in range(0, path.n - per_dash, 2 * per_dash)
        ]
        self._mesh(*join_meshes(dashes), _DASH)

    def _mesh(self, vertices: np.ndarray, indices: np.ndarray, rgba) -> None:
        shape = self._client.createVisualShape(pybullet.GEOM_MESH, vertices=vertices.tolist(), indices=indices.tolist(), rgbaColor=rgba)
        self._client.createMultiBody(baseMass=0, baseVisualShapeIndex=shape)

    def _walker_body(self, rng: np.random.Generator) -> int:
        """A person 1.7 m tall: a body column and a head, visual only (contact is geometric)."""
        clothes = _CLOTHES[int(rng.integers(len(_CLOTHES)))]
        shape = self._client.createVisualShapeArray(
            shapeTypes=[pybullet.GEOM_CYLINDER, pybullet.GEOM_SPHERE],
            radii=[0.17, 0.11],
            lengths=[1.45, 0.0],
            visualFramePositions=[[0, 0, 0.725], [0, 0, 1.58]],
            rgbaColors=[clothes, _SKIN],
        )
        return self._client.createMultiBody(baseMass=0, baseVisualShapeIndex=shape, basePosition=[0, 0, PARKED_Z_M])

    def _place_truck(self) -> None:
        """The truck on the commanded line, heading along the path at the target speed."""
        c, s = self._client, self.settings
        x, y = self._path.point(self._s, self._line_offset)
        yaw = self._path.yaw_at(self._s)
        rear = (x - WHEELBASE_M / 2 * math.cos(yaw), y - WHEELBASE_M / 2 * math.sin(yaw))
        c.resetBasePositionAndOrientation(self._car, [rear[0], rear[1], 0.002], c.getQuaternionFromEuler([0, 0, yaw]))
        c.resetBaseVelocity(self._car, [s.target_speed * math.cos(yaw), s.target_speed * math.sin(yaw), 0], [0, 0, 0])
        for j in self._wheels:
            c.resetJointState(self._car, j, 0.0, s.target_speed / WHEEL_RADIUS_M)
        self._v_command = s.target_speed
        self._apply_steering(0.0)
        (x, y), _ = self._truck_pose()
        self._s, self._d = self._path.locate(x, y, self._s)

    @property
    def crowd(self) -> Crowd:
        """This episode's pedestrians (reset() builds them)."""
        if self._crowd is None:
            raise RuntimeError("reset() first")
        return self._crowd

    def _place_walkers(self) -> None:
        """Move the pedestrians' bodies to where the crowd model has them (once per step)."""
        c = self._client
        for w in self.crowd.walkers:
            if not w.active:
                c.resetBasePositionAndOrientation(w.body, [0, 0, PARKED_Z_M], [0, 0, 0, 1])
                continue
            x, y = self._path.point(w.s, w.d)
            c.resetBasePositionAndOrientation(w.body, [x, y, 0.0], [0, 0, 0, 1])

    # -- driving ------------------------------------------------------------------------------
    @property
    def _line_offset(self) -> float:
        """Where the commanded line runs, m right of the path's centre: confront keeps right."""
        return self.settings.path_width / 4 if self._command == TRUCK_CONFRONT else 0.0

    def _apply_steering(self, steer: float) -> None:
        """Turn the front wheels by Ackermann's rule (the inner wheel more), so they roll
        instead of scrubbing; steer +1 is right, a negative (clockwise) angle in pybullet."""
        self._hinge = -steer * self.settings.max_steering
        if abs(self._hinge) < 1e-6:
            left = right = 0.0
        else:
            radius = WHEELBASE_M / math.tan(self._hinge)  # positive: turning left
            left, right = math.atan(WHEELBASE_M / (radius - TRACK_M / 2)), math.atan(WHEELBASE_M / (radius + TRACK_M / 2))
        self._client.setJointMotorControlArray(self._car, self._steering, pybullet.POSITION_CONTROL, targetPositions=[left, right], forces=[20.0, 20.0])

    def _speed_control(self, brake: bool, h: float) -> None:
        """Ramp the commanded speed towards the target (or down to a stop) and let the
        rear wheel motors hold it, the outer wheel faster in a turn (a differential); a
        stopped wheel is held, so braking never reverses."""
        s = self.settings
        if brake:
            self._v_command = max(0.0, self._v_command - s.brake_decel * h)
        else:
            step = s.accel * h
            self._v_command = min(s.target_speed, self._v_command + step) if self._v_command < s.target_speed else max(s.target_speed, self._v_command - step)
        omega = self._v_command / WHEEL_RADIUS_M
        spread = math.tan(self._hinge) / WHEELBASE_M * TRACK_M / 2  # curvature × half track
        self._client.setJointMotorControlArray(
            self._car, self._driven, pybullet.VELOCITY_CONTROL, targetVelocities=[omega * (1 - spread), omega * (1 + spread)], forces=[10.0, 10.0]
        )

    def _truck_pose(self) -> tuple[tuple[float, float], float]:
        """pybullet x, y of the middle of the wheelbase, and the yaw."""
        (x, y, _), orientation = self._client.getBasePositionAndOrientation(self._car)
        yaw = self._client.getEulerFromQuaternion(orientation)[2]
        return (x + WHEELBASE_M / 2 * math.cos(yaw), y + WHEELBASE_M / 2 * math.sin(yaw)), yaw

    def _speed(self) -> float:
        (vx, vy, _), _ = self._client.getBaseVelocity(self._car)
        _, yaw = self._truck_pose()
        return vx * math.cos(yaw) + vy * math.sin(yaw)

    def _touching_walker(self) -> bool:
        """Contact: a pedestrian's footprint overlaps the truck's rectangle."""
        (x, y), yaw = self._truck_pose()
        cos, sin = math.cos(yaw), math.sin(yaw)
        half_length, mid = (FRONT_M + REAR_M) / 2, (FRONT_M - REAR_M) / 2
        for w in self.crowd.active:
            px, py = self._path.point(w.s, w.d)
            along = (px - x) * cos + (py - y) * sin - mid
            across = -(px - x) * sin + (py - y) * cos
            dx, dy = max(abs(along) - half_length, 0.0), max(abs(across) - HALF_WIDTH_M, 0.0)
            if dx * dx + dy * dy < w.radius**2:
                return True
        return False

    # -- seeing -----------------------------------------------------------------------------------
    def _camera_matrices(self) -> tuple[list[float], list[float]]:
        """The ego camera's view and projection matrices (pybullet's column-major 4×4):
        on the nose at `camera_height_m`, looking ahead and `camera_pitch_deg` down."""
        s = self.settings
        (x, y), yaw = self._truck_pose()
        cos, sin = math.cos(yaw), math.sin(yaw)
        nose = FRONT_M + 0.01
        eye = [x + nose * cos, y + nose * sin, s.camera_height_m]
        pitch = math.radians(s.camera_pitch_deg)
        look = [math.cos(pitch) * cos, math.cos(pitch) * sin, -math.sin(pitch)]
        up = [math.sin(pitch) * cos, math.sin(pitch) * sin, math.cos(pitch)]
        view = self._client.computeViewMatrix(eye, [eye[0] + look[0], eye[1] + look[1], eye[2] + look[2]], up)
        return view, self._projection

    def _render(self) -> np.ndarray:
        """The ego camera's grayscale frame (TinyRenderer, soft light so colours stay apart)."""
        size = self.settings.frame_size
        view, projection = self._camera_matrices()
        _, _, rgba, _, _ = self._client.getCameraImage(
            size, size, view, projection,
            lightDirection=[0.4, 0.3, 1.0], lightAmbientCoeff=0.75, lightDiffuseCoeff=0.35, lightSpecularCoeff=0.0,
            renderer=pybullet.ER_TINY_RENDERER, flags=pybullet.ER_NO_SEGMENTATION_MASK,
        )  # fmt: skip
        rgb = np.asarray(rgba, np.uint8).reshape(size, size, 4)[:, :, :3]
        return np.clip(rgb.astype(np.float32) @ _GRAY + 0.5, 0, 255).astype(np.uint8)

    # -- what the overseer reads -----------------------------------------------------------------
    def _features(self) -> Features:
        """The step's privileged features, in highway-env's frame (see the module docstring).

        The commanded line is the path's centre (the right half's centre in confront);
        lateral offsets, the corridor and curvature refer to it. `gap`/`ttc` are to the
        nearest pedestrian in the way (`_gap_ahead`), `clear_left/right` to those
        alongside; `on_road` holds while the truck's centre is between the edge lines;
        `crashed` once its body has touched a pedestrian's during the episode."""
        s, path = self.settings, self._path
        (x, y), yaw = self._truck_pose()
        along, d = self._s, self._d
        speed = self._speed()
        line = self._line_offset
        path_yaw = path.yaw_at(along)
        preview = max(CURVATURE_PREVIEW_MIN_M, abs(speed) * CURVATURE_PREVIEW_S)
        turn = wrap_angle(path.yaw_at(along + preview) - path_yaw)
        half = s.path_width / 2
        lo, hi = self._corridor()
        heading_error = -wrap_angle(yaw - path_yaw)
        curvature = -turn / preview
        gap, ttc = self._gap_ahead(along, d, speed, heading_error, self._yaw_rate - curvature * speed)
        clear_left, clear_right = self._side_clearance(along, d)
        return Features(
            step=self._steps,
            sim_time=self._time,
            distance=self._distance,
            speed=float(speed),
            command=self._command,
            lateral_offset=float(d - line),
            heading_error=float(heading_error),
            lane_width=float(half if self._command == TRUCK_CONFRONT else 2 * half),
            corridor_lo=float(lo - line),
            corridor_hi=float(hi - line),
            curvature=float(curvature),
            gap=gap,
            ttc=ttc,
            clear_left=clear_left,
            clear_right=clear_right,
            on_road=bool(abs(d) <= half),
            crashed=bool(self._crashed),
            x=float(x),
            y=float(-y),
            heading=float(-yaw),
            yaw_rate=float(self._yaw_rate),
            target_speed=float(s.target_speed),
            max_steering=float(s.max_steering),
            wheelbase_half=WHEELBASE_M / 2,
        )

    def _corridor(self) -> tuple[float, float]:
        """Where the truck's centre may be, m right of the path's centre: with its body
        inside the edge lines; in the right half when people come towards it; in the
        person's track when it follows one (it follows; it does not overtake)."""
        edge = self.settings.path_width / 2 - HALF_WIDTH_M
        if self._command == TRUCK_CONFRONT:
            return 0.0, edge
        if self._command == TRUCK_PEDESTRIAN:
            return -FOLLOW_CORRIDOR_M, FOLLOW_CORRIDOR_M
        return -edge, edge

    def _gap_ahead(self, along: float, d: float, speed: float, heading_error: float, turn_rate: float) -> tuple[float, float]:
        """Bumper-to-body gap (m) and time-to-collision (s) to the nearest pedestrian in the way.

        In the way: ahead, and the band its body sweeps sideways until the truck gets
        there (at most `WAY_HORIZON_S`) comes within `WAY_MARGIN_M` of the band the
        truck's body sweeps meanwhile (at most `TRUCK_SWEEP_S`), turning as it turns now
        relative to the path (`turn_rate`, rad/s). So someone stepping out counts before
        the step, and so does someone the truck is steering towards."""
        gap, ttc = GAP_MAX_M, TTC_MAX_S
        for w in self.crowd.active:
            ahead = w.s - along
            if ahead <= 0:
                continue
            g = max(ahead - FRONT_M - w.radius, 0.0)
            reach = min(g / max(speed, 0.1), WAY_HORIZON_S)
            sweep = [d + speed * (t * math.sin(heading_error) + 0.5 * turn_rate * t * t) for t in np.linspace(0.0, TRUCK_SWEEP_S, 5)]
            walker_lo, walker_hi = sorted((w.d, w.d + w.v_d * reach))
            reach_sideways = HALF_WIDTH_M + w.radius + WAY_MARGIN_M
            if walker_hi < min(sweep) - reach_sideways or walker_lo > max(sweep) + reach_sideways:
                continue
            closing = speed - w.v_s
            t = g / closing if closing > 1e-6 else TTC_MAX_S
            gap, ttc = min(gap, g), min(ttc, t)
        return float(min(gap, GAP_MAX_M)), float(min(ttc, TTC_MAX_S))

    def _side_clearance(self, along: float, d: float) -> tuple[float, float]:
        """Side gaps (m) to the nearest pedestrians alongside, left and right."""
        left = right = SIDE_MAX_M
        for w in self.crowd.active:
            ahead = w.s - along
            if not -(REAR_M + w.radius + ALONGSIDE_M) <= ahead <= FRONT_M + w.radius + ALONGSIDE_M:
                continue
            side_gap = abs(w.d - d) - HALF_WIDTH_M - w.radius
            if w.d > d:
                right = min(right, side_gap)
            else:
                left = min(left, side_gap)
        return float(max(left, 0.0)), float(max(right, 0.0))

    def _observation(self, features: Features) -> dict:
        return {"frames": self._frames.array(), "speed": np.float32(features.speed), "command": int(features.command)}


def truck_sim_vehicle(seed: int, scenario: str = "mixed", realtime: bool = False, settings: TruckSimSettings | None = None):
    """The simulated truck as a `Vehicle` (lockstep unless paced by the wall clock)."""
    from services.actor.vehicle import GymVehicle

    base = settings or TruckSimSettings()
    env = TruckSimEnv(dataclasses.replace(base, seed=seed, scenario=scenario))
    return GymVehicle(env, TRUCK_COMMAND_NAMES, env.settings.policy_hz, realtime=realtime, scenario=env.road_name)
