"""The real truck's backend against real pseudo-terminals: the exact bytes on the wire,
the watchdog's brake within its deadline, e-stop latching, replayed camera frames and
the settings file. The pty's slave is the truck's serial port; the test reads the master."""

import importlib.util
import logging
import math
import os
import select
import sys
import threading
import time
import tty
import types
from pathlib import Path

import msgspec
import numpy as np
import pytest

from common.driving import ActionError
from services.actor.truck import BRAKED, DeadReckoning, TruckVehicle
from services.actor.truck_io import (
    ArduinoController,
    FrameFuser,
    MaestroController,
    OpenCVCamera,
    PCA9685Controller,
    RealSenseCamera,
    ReplayCamera,
    arduino_line,
    fuse_frames,
    maestro_set_target,
    pca9685_ticks,
    resize_area,
    steering_pulse,
    to_gray,
)
from services.actor.truck_settings import (
    CameraSettings,
    MotionSettings,
    SerialSettings,
    SteeringSettings,
    ThrottleSettings,
    TruckSettings,
    TruckSettingsError,
    dump_truck_settings,
    load_truck_settings,
)
from services.actor.watchdog import Watchdog

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "truck.example.toml"


class Pty:
    """A pseudo-terminal pair in raw mode: the code under test opens `port`, the test reads."""

    def __init__(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)

    def read(self, n: int, timeout: float = 2.0) -> tuple[bytes, float]:
        """Exactly n bytes (or fewer at the timeout) and the time the first one arrived."""
        data, first, deadline = b"", None, time.monotonic() + timeout
        while len(data) < n:
            ready, _, _ = select.select([self.master], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                break
            first = first or time.monotonic()
            data += os.read(self.master, n - len(data))
        return data, first

    def take(self, n: int) -> bytes:
        return self.read(n)[0]

    def pending(self, wait: float = 0.05) -> bytes:
        """Whatever arrives within `wait` seconds."""
        data = b""
        while select.select([self.master], [], [], wait)[0]:
            data += os.read(self.master, 4096)
        return data

    def close(self):
        os.close(self.master)
        os.close(self.slave)


@pytest.fixture
def pty():
    p = Pty()
    yield p
    p.close()


@pytest.fixture
def recording(tmp_path):
    """Six random 120×160 RGB frames, as a camera would have recorded them."""
    frames = np.random.default_rng(0).integers(0, 256, (6, 120, 160, 3), dtype=np.uint8)
    path = tmp_path / "frames.npy"
    np.save(path, frames)
    return path, frames


class FakeSMBus:
    """A test double of ``smbus2.SMBus`` that records every write: the PCA9685 backend is
    pure register arithmetic, and no I2C bus exists here."""

    opened: list["FakeSMBus"] = []

    def __init__(self, bus):
        self.bus, self.writes, self.closed = bus, [], False
        FakeSMBus.opened.append(self)

    def write_byte_data(self, address, register, value):
        self.writes.append(("byte", address, register, value))

    def write_i2c_block_data(self, address, register, data):
        self.writes.append(("block", address, register, list(data)))

    def close(self):
        self.closed = True

    def take(self) -> list:
        out, self.writes = self.writes, []
        return out


PCA9685_INIT = [("byte", 0x40, 0x00, 0x10), ("byte", 0x40, 0xFE, 121), ("byte", 0x40, 0x00, 0x20), ("byte", 0x40, 0x01, 0x04)]
"""Sleep, the 50 Hz prescaler, wake with auto-increment, totem-pole outputs."""


def pca9685_update(steer_ticks, throttle_ticks, steer_channel=0, throttle_channel=1, address=0x40):
    return [
        ("block", address, 0x06 + 4 * steer_channel, [0, 0, steer_ticks & 0xFF, steer_ticks >> 8]),
        ("block", address, 0x06 + 4 * throttle_channel, [0, 0, throttle_ticks & 0xFF, throttle_ticks >> 8]),
    ]


@pytest.fixture
def fake_smbus2(monkeypatch):
    """``import smbus2`` gives the double; yields the list of buses opened."""
    FakeSMBus.opened = []
    monkeypatch.setitem(sys.modules, "smbus2", types.SimpleNamespace(SMBus=FakeSMBus))
    return FakeSMBus.opened


def truck_settings(port, recording_path, protocol="maestro", watchdog_s=5.0, episode_seconds=60.0, cameras=None):
    return TruckSettings(
        serial=SerialSettings(port=port, protocol=protocol),
        cameras=cameras or (CameraSettings(kind="replay", path=str(recording_path)),),
        steering=SteeringSettings(channel=0, centre_us=1500.0, min_us=1100.0, max_us=1900.0, direction=-1),
        throttle=ThrottleSettings(channel=1, neutral_us=1500.0, min_us=1300.0, max_us=1700.0, cruise_us=1560.0, brake_us=1450.0),
        motion=MotionSettings(cruise_speed=1.0, wheelbase=0.3, max_steering=0.4, lane_width=1.2),
        watchdog_s=watchdog_s,
        episode_seconds=episode_seconds,
    )


def maestro(steer_us, throttle_us):
    return maestro_set_target(0, steer_us) + maestro_set_target(1, throttle_us)


CONNECT = maestro(1500, 1500)  # centre, neutral
BRAKE = maestro(1500, 1450)  # centre, the brake pulse


# -- protocols and calibration --------------------------------------------------------


def test_maestro_set_target_bytes():
    # 1500 µs = 6000 quarter-µs = 46 * 128 + 112
    assert maestro_set_target(0, 1500) == bytes([0x84, 0x00, 0x70, 0x2E])
    # 1000.1 µs rounds to 4000 quarter-µs = 31 * 128 + 32
    assert maestro_set_target(5, 1000.1) == bytes([0x84, 0x05, 0x20, 0x1F])
    with pytest.raises(ValueError, match="channel"):
        maestro_set_target(24, 1500)


def test_arduino_line_format():
    assert arduino_line(1500, 1612.4) == b"S1500 T1612\n"
    assert arduino_line(999.5, 2000) == b"S1000 T2000\n"
    with pytest.raises(ValueError, match="throttle"):
        arduino_line(1500, 2600)


def test_pca9685_ticks_are_pulses_in_4096ths_of_the_50hz_frame():
    # 25 MHz / (4096 × 122) = 50.03 Hz; a tick is 122 / 25 MHz = 4.88 µs
    assert [pca9685_ticks(us) for us in (1000, 1500, 1560, 2000)] == [205, 307, 320, 410]
    assert pca9685_ticks(1500) == round(1500e-6 * 50 * 4096)  # close to the nominal 50 Hz's 307.2


def test_pca9685_controller_writes_exact_registers():
    bus = FakeSMBus(1)
    ctl = PCA9685Controller("/dev/i2c-1", 0x41, steer_channel=2, throttle_channel=3, open_bus=lambda b: bus)
    assert bus.take() == [(kind, 0x41, reg, v) for kind, _, reg, v in PCA9685_INIT]
    ctl.set_targets(1500, 1600)  # 1600 µs → 327.87 → 328 = 0x148
    assert bus.take() == [("block", 0x41, 0x0E, [0, 0, 0x33, 0x01]), ("block", 0x41, 0x12, [0, 0, 0x48, 0x01])]
    with pytest.raises(ValueError, match="throttle"):
        ctl.set_targets(1500, 2600)
    assert bus.take() == []
    ctl.close()
    ctl.close()  # idempotent
    assert bus.closed
    with pytest.raises(RuntimeError, match="closed"):
        ctl.set_targets(1500, 1500)
    opened = []
    with pytest.raises(ValueError, match="channel 16"):
        PCA9685Controller("/dev/i2c-1", 0x40, 0, 16, open_bus=opened.append)
    assert opened == []  # checked before the bus opens


def test_steering_calibration_is_linear_per_side_and_clamped():
    cal = {"centre_us": 1500, "min_us": 1200, "max_us": 1900}
    assert steering_pulse(0.0, **cal) == 1500
    assert steering_pulse(1.0, **cal) == 1900
    assert steering_pulse(0.5, **cal) == 1700
    assert steering_pulse(-0.5, **cal) == 1350  # the shorter side has its own slope
    assert steering_pulse(-1.0, **cal) == 1200
    assert steering_pulse(1.0, **cal, direction=-1) == 1200  # servo mounted the other way: +1 → min
    assert steering_pulse(1.5, **cal) == 1900 and steering_pulse(-3.0, **cal) == 1200  # beyond ±1: clamped


def test_controllers_write_exact_bytes_to_the_port(pty):
    maestro_ctl = MaestroController(pty.port, 115200, steer_channel=2, throttle_channel=3)
    maestro_ctl.set_targets(1500, 1600)
    # 1600 µs = 6400 = 50 * 128 + 0
    assert pty.take(8) == bytes([0x84, 2, 0x70, 0x2E, 0x84, 3, 0x00, 0x32])
    maestro_ctl.close()
    maestro_ctl.close()  # idempotent
    arduino_ctl = ArduinoController(pty.port, 115200)
    arduino_ctl.set_targets(1234.4, 1500)
    assert pty.take(12) == b"S1234 T1500\n"
    arduino_ctl.close()


# -- the vehicle on the wire ----------------------------------------------------------


def test_truck_applies_calibration_and_says_what_it_applied(pty, recording):
    truck = TruckVehicle(truck_settings(pty.port, recording[0]))
    with truck:
        assert pty.take(8) == CONNECT  # centre and neutral before anything else
        truck.start_episode(seed=11)
        assert truck.episode == 11
        assert pty.take(8) == BRAKE  # an episode starts braked
        # steer +1 with direction -1 → the min pulse (1100 µs = 4400 = 34 * 128 + 48); cruise 1560 µs = 6240 = 48 * 128 + 96
        applied = truck.send_action([1.0, 0.0])
        assert pty.take(8) == bytes([0x84, 0, 0x30, 0x22, 0x84, 1, 0x60, 0x30])
        assert applied.dtype == np.float32 and applied.tolist() == [1.0, 0.0]
        # steer 0.25 → 1500 - 0.25 * 400 = 1400 µs (5600 = 43 * 128 + 96); brake 1450 µs (5800 = 45 * 128 + 40)
        applied = truck.send_action([0.25, 1.0])
        assert pty.take(8) == bytes([0x84, 0, 0x60, 0x2B, 0x84, 1, 0x28, 0x2D])
        assert applied.tolist() == [0.25, 1.0]
        with pytest.raises(ActionError):
            truck.send_action([1.5, 0.0])
        with pytest.raises(ActionError):
            truck.send_action([0.0, 0.5])
        assert pty.pending() == b""  # an illegal action touches nothing
    assert pty.take(8) == BRAKE  # disconnect brakes
    truck.disconnect()  # idempotent
    assert pty.pending() == b""
    assert not any(t.name == "truck-watchdog" for t in threading.enumerate())
    with pytest.raises(RuntimeError, match="connect"):
        truck.send_action([0.0, 0.0])


def test_truck_over_the_arduino_line_protocol(pty, recording):
    with TruckVehicle(truck_settings(pty.port, recording[0], protocol="arduino")) as truck:
        assert pty.take(12) == b"S1500 T1500\n"
        truck.start_episode()
        assert pty.take(12) == b"S1500 T1450\n"
        truck.send_action([-1.0, 0.0])  # direction -1: full left is the max pulse
        assert pty.take(12) == b"S1900 T1560\n"
        truck.stop()
        assert pty.take(12) == b"S1500 T1450\n"


def test_truck_over_a_pca9685(fake_smbus2, recording):
    with TruckVehicle(truck_settings("/dev/i2c-1", recording[0], protocol="pca9685")) as truck:
        (bus,) = fake_smbus2
        assert bus.bus == "/dev/i2c-1"
        assert bus.take() == PCA9685_INIT + pca9685_update(307, 307)  # then centre, neutral
        truck.start_episode()
        assert bus.take() == pca9685_update(307, 297)  # braked: 1450 µs → 297.13
        truck.send_action([1.0, 0.0])  # direction -1: full right is the min pulse, 1100 µs → 225.41; cruise 1560 µs
        assert bus.take() == pca9685_update(225, 320)
        truck.send_action([-0.5, 0.0])  # 1500 + 0.5 × 400 = 1700 µs → 348.36
        assert bus.take() == pca9685_update(348, 320)
        truck.stop()
        assert bus.take() == pca9685_update(307, 297)
    assert bus.take() == pca9685_update(307, 297) and bus.closed  # disconnect brakes, then closes


def test_a_dry_run_needs_no_hardware(recording):
    # pyserial's loop:// port and a replay camera: the whole truck without a truck
    with TruckVehicle(truck_settings("loop://", recording[0])) as truck:
        ob = truck.start_episode(seed=3)
        truck.watchdog.feed()
        assert truck.send_action([0.5, 0.0]).tolist() == [0.5, 0.0]
        assert truck.get_observation().features.step == 1 and ob.frames.shape == (4, 84, 84)


# -- the watchdog ---------------------------------------------------------------------


def test_watchdog_brakes_on_time_and_recovers(pty, recording):
    watchdog_s = 0.4
    with TruckVehicle(truck_settings(pty.port, recording[0], watchdog_s=watchdog_s)) as truck:
        truck.start_episode()
        pty.take(16)  # connect, start
        drive = maestro(1400, 1560)  # steer 0.25 with direction -1
        for _ in range(6):  # fed every 0.1 s for 0.6 s, longer than watchdog_s: never trips
            truck.watchdog.feed()
            assert truck.send_action([0.25, 0.0]).tolist() == [0.25, 0.0]
            assert pty.take(8) == drive
            time.sleep(0.1)
        truck.watchdog.feed()
        last_feed = time.monotonic()
        data, arrived = pty.read(8, timeout=2.0)
        assert data == BRAKE
        latency = arrived - last_feed
        print(f"watchdog brake latency {latency * 1000:.1f} ms (watchdog_s {watchdog_s * 1000:.0f} ms)")
        assert watchdog_s - 0.05 <= latency <= watchdog_s + 0.05
        assert pty.pending(0.1) == b""  # braked once, not over and over
        # Tripped: the truck stays braked whatever it is told ...
        assert truck.send_action([0.25, 0.0]).tolist() == BRAKED.tolist()
        assert pty.take(8) == BRAKE
        # ... until the overseer is heard again.
        assert truck.watchdog.feed()
        assert truck.send_action([0.25, 0.0]).tolist() == [0.25, 0.0]
        assert pty.take(8) == drive


def start_driving(truck, pty) -> None:
    """Start an episode, hear the overseer once and drive one step; the pty's bytes so far are read."""
    truck.start_episode()
    pty.take(16)  # connect, start
    truck.watchdog.feed()
    truck.send_action([0.0, 0.0])
    pty.take(8)


def test_watchdog_trip_brakes_at_once_and_clears_on_feed(pty, recording):
    with TruckVehicle(truck_settings(pty.port, recording[0])) as truck:
        start_driving(truck, pty)
        t0 = time.monotonic()
        truck.watchdog.trip("weights failed validation")
        data, arrived = pty.read(8)
        assert data == BRAKE and arrived - t0 < 0.05
        assert truck.watchdog.reason == "weights failed validation"
        assert truck.send_action([0.0, 0.0]).tolist() == BRAKED.tolist()
        pty.take(8)
        truck.watchdog.feed()
        assert truck.send_action([0.0, 0.0]).tolist() == [0.0, 0.0]


def test_estop_latches_until_reset(pty, recording):
    with TruckVehicle(truck_settings(pty.port, recording[0])) as truck:
        start_driving(truck, pty)
        truck.estop("operator pressed the button")
        assert pty.take(8) == BRAKE
        assert truck.watchdog.feed() is False  # the overseer cannot clear it
        assert truck.send_action([0.0, 0.0]).tolist() == BRAKED.tolist()
        pty.take(8)
        assert truck.get_observation().end_reason == "estop"
        assert truck.start_episode().end_reason == "estop"  # a new episode keeps it unless asked
        pty.pending()
        ob = truck.start_episode(clear_estop=True)
        assert ob.end_reason is None and not truck.watchdog.estopped
        pty.take(8)
        truck.watchdog.feed()
        assert truck.send_action([0.0, 0.0]).tolist() == [0.0, 0.0]


def test_watchdog_alone_trips_once_and_stops_cleanly(caplog):
    caplog.set_level(logging.INFO, logger="services.actor.watchdog")
    trips = []
    dog = Watchdog(0.1, on_brake=lambda reason: trips.append((time.monotonic(), reason)))
    started = time.monotonic()  # before start(): the deadline counts from inside it
    dog.start()
    time.sleep(0.35)
    assert len(trips) == 1 and "no heartbeat" in trips[0][1]  # braked once, held
    assert 0.1 <= trips[0][0] - started < 0.16
    assert dog.tripped and dog.feed() and not dog.tripped
    assert "watchdog tripped: no heartbeat" in caplog.text and "watchdog recovered" in caplog.text
    dog.estop("test")
    assert dog.tripped and dog.estopped and len(trips) == 2
    dog.reset()
    assert not dog.tripped
    t0 = time.monotonic()
    dog.stop()
    assert time.monotonic() - t0 < 0.1
    dog.stop()


# -- frames ---------------------------------------------------------------------------


def test_area_resize_by_hand():
    block = np.array([[0, 2, 4, 6], [2, 4, 6, 8], [10, 10, 20, 20], [30, 30, 40, 40]], dtype=float)
    assert resize_area(block, 2, 2).tolist() == [[2.0, 6.0], [20.0, 30.0]]
    # 3 → 2: output pixel 0 covers input [0, 1.5): weights 1 and 0.5 (over 1.5) per axis
    a = np.arange(9, dtype=float).reshape(3, 3) * 9  # [[0, 9, 18], [27, 36, 45], [54, 63, 72]]
    out = resize_area(a, 2, 2)
    assert out[0, 0] == pytest.approx((0 * 1 + 9 * 0.5 + 27 * 0.5 + 36 * 0.25) / 2.25)  # = 12
    assert out[0, 0] == pytest.approx(12.0)
    assert out[1, 1] == pytest.approx((36 * 0.25 + 45 * 0.5 + 63 * 0.5 + 72 * 1) / 2.25)  # = 60
    rgb = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 255]]], dtype=np.uint8)
    assert np.rint(to_gray(rgb)).tolist() == [[76, 150], [29, 255]]


def reference_area_resize(img, size):
    """Slow, obvious area averaging: each output pixel integrates the input over its square."""
    h, w = img.shape
    out = np.zeros((size, size))
    for i in range(size):
        for j in range(size):
            y0, y1, x0, x1 = i * h / size, (i + 1) * h / size, j * w / size, (j + 1) * w / size
            total = 0.0
            for y in range(int(y0), min(h, math.ceil(y1))):
                for x in range(int(x0), min(w, math.ceil(x1))):
                    total += img[y, x] * (min(y1, y + 1) - max(y0, y)) * (min(x1, x + 1) - max(x0, x))
            out[i, j] = total / ((y1 - y0) * (x1 - x0))
    return out


def test_replayed_frames_become_the_policy_stack(pty, recording):
    path, frames = recording
    expected = [np.clip(np.rint(reference_area_resize(to_gray(f), 84)), 0, 255).astype(np.uint8) for f in frames[:3]]
    with TruckVehicle(truck_settings(pty.port, path)) as truck:
        ob = truck.start_episode()
        assert ob.frames.shape == (4, 84, 84) and ob.frames.dtype == np.uint8
        assert all(np.array_equal(f, expected[0]) for f in ob.frames)  # padded with the first frame
        ob = truck.get_observation()
        assert np.array_equal(ob.frames[-1], expected[1]) and np.array_equal(ob.frames[-2], expected[0])
        ob = truck.get_observation()
        assert np.array_equal(ob.frames[-1], expected[2]) and np.array_equal(ob.frames[0], expected[0])
        assert ob.policy_input()["frames"] is ob.frames


def test_replay_loops_and_npz(tmp_path):
    gray = np.arange(2 * 4 * 4, dtype=np.uint8).reshape(2, 4, 4)
    np.savez(tmp_path / "rec.npz", frames=gray)
    camera = ReplayCamera(tmp_path / "rec.npz")
    assert [camera.read()[0, 0] for _ in range(3)] == [0, 16, 0]
    np.save(tmp_path / "bad.npy", gray.astype(np.float32))
    with pytest.raises(RuntimeError, match="uint8"):
        ReplayCamera(tmp_path / "bad.npy")


def test_two_cameras_are_tiled_side_by_side(pty, tmp_path):
    np.save(tmp_path / "dark.npy", np.zeros((1, 60, 80), np.uint8))
    np.save(tmp_path / "bright.npy", np.full((1, 30, 40, 3), 200, np.uint8))
    cameras = (CameraSettings(kind="replay", path=str(tmp_path / "dark.npy")), CameraSettings(kind="replay", path=str(tmp_path / "bright.npy")))
    with TruckVehicle(truck_settings(pty.port, None, cameras=cameras)) as truck:
        newest = truck.start_episode().frames[-1]
    assert (newest[:, :42] == 0).all() and (newest[:, 42:] == 200).all()
    fuser = FrameFuser(frame_size=8, frame_stack=2)
    assert fuser.push([np.zeros((4, 4), np.uint8)]).shape == (2, 8, 8)
    assert fuse_frames([np.full((5, 5), 7, np.uint8)] * 3, 6).tolist() == [[7] * 6] * 6


@pytest.mark.skipif(importlib.util.find_spec("cv2") is not None, reason="OpenCV is installed")
def test_opencv_camera_without_the_extra_says_how_to_get_it():
    with pytest.raises(ImportError, match=r"pip install -e \.\[truck\]"):
        OpenCVCamera(0)


@pytest.mark.skipif(importlib.util.find_spec("pyrealsense2") is not None, reason="pyrealsense2 is installed")
def test_realsense_camera_without_the_extra_says_how_to_get_it():
    with pytest.raises(ImportError, match=r"pip install -e \.\[truck\]"):
        RealSenseCamera()


# -- what the truck knows of itself ---------------------------------------------------


def test_dead_reckoning_is_highway_envs_bicycle_model():
    exact = DeadReckoning(wheelbase_half=0.15, max_steering=0.4)
    exact.advance(1.0, speed=1.0, steer=0.5)
    # highway-env's own Euler steps, small enough to converge
    x = y = heading = 0.0
    beta = math.atan(0.5 * math.tan(0.5 * 0.4))
    for _ in range(10000):
        x += 1.0 * math.cos(heading + beta) * 1e-4
        y += 1.0 * math.sin(heading + beta) * 1e-4
        heading += 1.0 * math.sin(beta) / 0.15 * 1e-4
    assert (exact.x, exact.y, exact.heading) == pytest.approx((x, y, heading), abs=1e-4)
    assert exact.y > 0 and exact.heading > 0  # steering right: y down, clockwise positive
    straight = DeadReckoning(0.15, 0.4)
    straight.advance(2.0, 1.5, 0.0)
    assert (straight.x, straight.y, straight.distance) == pytest.approx((3.0, 0.0, 3.0))


def test_features_from_dead_reckoning(pty, recording):
    with TruckVehicle(truck_settings(pty.port, recording[0])) as truck:
        truck.command = "confront"
        ob = truck.start_episode()
        episode, f = truck.episode, ob.features
        assert episode >= 1_700_000_000_000  # no seed: Unix ms, never reused by a restart
        assert ob.command == f.command == 2 and f.step == 0 and f.speed == 0.0
        assert (f.gap, f.ttc, f.clear_left, f.clear_right) == (200.0, 100.0, 10.0, 10.0)
        assert f.on_road and not f.crashed and f.lateral_offset == 0.0
        assert (f.lane_width, f.corridor_lo, f.corridor_hi, f.wheelbase_half) == (1.2, -0.6, 0.6, 0.15)
        truck.watchdog.feed()
        t0 = time.monotonic()
        truck.send_action([0.0, 0.0])
        time.sleep(0.2)
        f = truck.get_observation().features
        driven = time.monotonic() - t0
        assert f.step == 1 and f.speed == 1.0 and f.target_speed == 1.0
        assert 0.2 <= f.x <= driven and f.y == 0.0 and f.distance == pytest.approx(f.x)  # 1 m/s, straight
        with pytest.raises(ValueError, match="command"):
            truck.command = 4
        first = truck.start_episode().features
        assert truck.episode > episode and first.x == 0.0 and first.distance == 0.0


def test_time_limit_ends_the_episode_braked(pty, recording):
    with TruckVehicle(truck_settings(pty.port, recording[0], episode_seconds=0.3)) as truck:
        truck.start_episode()
        truck.watchdog.feed()
        truck.send_action([0.0, 0.0])
        time.sleep(0.35)
        pty.pending()
        ob = truck.get_observation()
        assert ob.end_reason == "time_limit" and ob.features.sim_time >= 0.3
        assert pty.take(8) == BRAKE  # the ended episode leaves the truck braked
        assert truck.send_action([0.0, 0.0]).tolist() == BRAKED.tolist()


# -- the settings file ----------------------------------------------------------------


def test_example_settings_load():
    s = load_truck_settings(EXAMPLE)
    assert s.serial.protocol == "maestro" and s.cameras[0].kind == "opencv" and s.watchdog_s == 0.2
    assert s.control_hz == 5.0 and s.frame_size == 84 and s.frame_stack == 4


def test_settings_round_trip(tmp_path, recording):
    path = tmp_path / "truck.toml"
    path.write_text(
        """
watchdog_s = 0.3
first_episode = 100
[serial]
port = "loop://"
protocol = "arduino"
settle_s = 2
[steering]
centre_us = 1480
direction = -1
[[cameras]]
kind = "replay"
path = "frames.npy"
[[cameras]]
kind = "realsense"
serial = "0123"
"""
    )
    s = load_truck_settings(path)
    assert s.watchdog_s == 0.3 and s.first_episode == 100 and s.serial.settle_s == 2.0
    assert s.steering.centre_us == 1480.0 and s.steering.direction == -1 and s.throttle == ThrottleSettings()
    assert s.cameras[0].path == str(recording[0]) and s.cameras[1].serial == "0123"  # replay path: relative to the file
    again = tmp_path / "again.toml"
    again.write_text(dump_truck_settings(s))
    assert load_truck_settings(again) == s
    example = load_truck_settings(EXAMPLE)
    again.write_text(dump_truck_settings(example))
    assert load_truck_settings(again) == example


GOOD = """
[serial]
port = "/dev/ttyACM0"
[steering]
min_us = 1100
[[cameras]]
kind = "opencv"
"""


@pytest.mark.parametrize(
    "change, message",
    [
        (("min_us = 1100", "centre = 1500"), r"unknown key steering\.centre; steering takes channel, centre_us, min_us, max_us, direction$"),
        (("[serial]", "speed = 3\n[serial]"), r"unknown key speed; the top level takes serial, cameras, steering"),
        (('kind = "opencv"', 'kind = "opencv"\nzoom = 2'), r"unknown key cameras\[0\]\.zoom; cameras\[0\] takes kind, device, serial"),
        (("min_us = 1100", "direction = 2"), r"steering\.direction must be \+1 or -1"),
        (("min_us = 1100", "min_us = 1600"), r"steering\.min_us < centre_us < max_us"),
        (('port = "/dev/ttyACM0"', 'port = "/dev/ttyACM0"\nbaud = "fast"'), r"serial\.baud: expected int, got str 'fast'$"),
        (("[serial]", "frame_size = true\n[serial]"), r"frame_size: expected int, got bool True$"),
        (('kind = "opencv"', 'kind = "opencv"\ndevice = 1.5'), r"cameras\[0\]\.device: expected int \| str, got float 1\.5$"),
        (('[serial]\nport = "/dev/ttyACM0"', "serial = 3"), r"serial: expected a table, got int 3$"),
        (('kind = "opencv"', 'kind = "webcam"'), r"cameras\[0\]\.kind must be one of \('opencv', 'realsense', 'replay'\), got 'webcam'"),
        (('port = "/dev/ttyACM0"', 'protocol = "can"'), r"missing key serial\.port$"),
        (('port = "/dev/ttyACM0"', 'port = "x"\nprotocol = "can"'), r"serial\.protocol must be one of"),
        (('kind = "opencv"', 'kind = "opencv"\npath = "a.npy"'), r"cameras\[0\]\.path not used by kind 'opencv'"),
        (('kind = "opencv"', 'kind = "replay"'), r"cameras\[0\]\.path is required"),
        (('[[cameras]]\nkind = "opencv"', "[throttle]\ncruise_us = 1900"), r"missing key cameras$"),
        (("[steering]", "[throttle]\ncruise_us = 2100\n[steering]"), r"throttle\.cruise_us must be within \[min_us, max_us\]"),
        (("[serial]", "watchdog_s = 0.01\n[serial]"), r"watchdog_s must be >= 0.05"),
        (("[steering]", "[steering"), r"not valid TOML"),
    ],
)
def test_bad_settings_name_the_key(tmp_path, change, message):
    old, new = change
    assert old in GOOD
    path = tmp_path / "truck.toml"
    path.write_text(GOOD.replace(old, new, 1))
    with pytest.raises(TruckSettingsError, match=message) as err:
        load_truck_settings(path)
    assert str(path) in str(err.value)


def test_pca9685_settings(tmp_path):
    path = tmp_path / "truck.toml"
    path.write_text(GOOD.replace('port = "/dev/ttyACM0"', 'port = "/dev/i2c-1"\nprotocol = "pca9685"\ni2c_address = 0x41'))
    s = load_truck_settings(path)
    assert (s.serial.protocol, s.serial.port, s.serial.i2c_address) == ("pca9685", "/dev/i2c-1", 0x41)
    for bad, message in (
        (("min_us = 1100", "channel = 16"), r"steering\.channel must be within \[0, 15\] on a PCA9685"),
        (("[serial]", "[serial]\ni2c_address = 0x80"), r"serial\.i2c_address must be within \[0x03, 0x77\]"),
    ):
        path.write_text(GOOD.replace('port = "/dev/ttyACM0"', 'port = "/dev/i2c-1"\nprotocol = "pca9685"').replace(*bad, 1))
        with pytest.raises(TruckSettingsError, match=message):
            load_truck_settings(path)


def test_settings_checked_without_a_file_too():
    with pytest.raises(ValueError, match="channel"):
        TruckSettings(serial=SerialSettings(port="loop://"), cameras=(CameraSettings(kind="opencv"),), throttle=ThrottleSettings(channel=0))
    s = TruckSettings(serial=SerialSettings(port="loop://", protocol="arduino"), cameras=(CameraSettings(kind="opencv"),), throttle=ThrottleSettings(channel=0))
    assert msgspec.structs.replace(s, watchdog_s=1.0).watchdog_s == 1.0
