"""The real truck's settings and the TOML file they are read from.

Each table of the file is a frozen `msgspec.Struct` whose fields carry their defaults
and docstrings and whose ``__post_init__`` checks ranges (pulses within the servo's
range, the steering's centre between its ends, a camera's keys fitting its kind);
`tomllib` parses the file and `msgspec.convert` builds and type-checks the structs,
refusing unknown keys. Every error names the file, the key and what was expected
(`TruckSettingsError`). `dump_truck_settings` writes the text that reads back as the
same settings. Usage::

    settings = load_truck_settings("deploy/truck.toml")     # see deploy/truck.example.toml
    settings.steering.pulse(0.5)                            # µs for half right
    TruckVehicle(settings)                                  # services/actor/truck.py
"""

from __future__ import annotations

import json
import math
import re
import tomllib
import typing
from pathlib import Path

import msgspec

from services.actor.truck_io import (
    MAESTRO_CHANNELS,
    PCA9685_CHANNELS,
    PULSE_RANGE_US,
    Camera,
    OpenCVCamera,
    RealSenseCamera,
    ReplayCamera,
    steering_pulse,
)

PROTOCOLS = ("maestro", "arduino", "pca9685")
CAMERA_KINDS = ("opencv", "realsense", "replay")


class TruckSettingsError(ValueError):
    """A settings file (or settings) the truck must not run with; names the key."""


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


def _check_pulse(name: str, value: float) -> None:
    lo, hi = PULSE_RANGE_US
    _require(lo <= value <= hi, f"{name} must be within [{lo:.0f}, {hi:.0f}] µs, got {value}")


class _Table(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A table of the settings file: immutable, and a key it does not declare is an error
    (each table says frozen=True again, as it inherits it, so that type checkers see it).
    A check in ``__post_init__`` raises ValueError with a message that starts with the
    field's own name (the loader puts the table's path before it)."""


# -- settings -------------------------------------------------------------------------


class SerialSettings(_Table, frozen=True):
    """The link to the servo controller."""

    port: str
    """Serial device (``/dev/ttyACM0``) or a pyserial URL (``loop://`` for a dry run); pca9685: the I2C bus device (``/dev/i2c-1``)."""
    protocol: str = "maestro"
    """`maestro` (Pololu compact protocol), `arduino` (the ``S<us> T<us>`` line protocol) or `pca9685` (I2C PWM board)."""
    baud: int = 115200
    """Baud rate (a Maestro in USB Dual Port mode ignores it)."""
    timeout_s: float = 0.1
    """Read/write timeout of the port, s: a wedged link raises instead of hanging."""
    settle_s: float = 0.0
    """Wait after opening the port before the first pulses, s (an Arduino resets on open: use ~2)."""
    i2c_address: int = 0x40
    """pca9685: the board's I2C address (0x40 unless its address pads are bridged)."""

    def __post_init__(self):
        _require(bool(self.port), "port must not be empty")
        _require(self.protocol in PROTOCOLS, f"protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        _require(self.baud > 0, f"baud must be > 0, got {self.baud}")
        _require(self.timeout_s > 0, f"timeout_s must be > 0, got {self.timeout_s}")
        _require(self.settle_s >= 0, f"settle_s must be >= 0, got {self.settle_s}")
        _require(0x03 <= self.i2c_address <= 0x77, f"i2c_address must be within [0x03, 0x77], got {self.i2c_address:#04x}")


class SteeringSettings(_Table, frozen=True):
    """The steering servo's channel and calibration."""

    channel: int = 0
    """Maestro or PCA9685 channel (the Arduino sketch picks its own pins)."""
    centre_us: float = 1500.0
    """Pulse that points the wheels straight ahead, µs."""
    min_us: float = 1000.0
    """Shortest pulse the linkage takes (one end of travel), µs."""
    max_us: float = 2000.0
    """Longest pulse the linkage takes (the other end), µs."""
    direction: int = 1
    """+1 if a longer pulse steers right, -1 if it steers left."""

    def __post_init__(self):
        _require(0 <= self.channel < MAESTRO_CHANNELS, f"channel must be within [0, {MAESTRO_CHANNELS - 1}], got {self.channel}")
        for name in ("centre_us", "min_us", "max_us"):
            _check_pulse(name, getattr(self, name))
        _require(self.min_us < self.centre_us < self.max_us, f"min_us < centre_us < max_us must hold, got {self.min_us}, {self.centre_us}, {self.max_us}")
        _require(self.direction in (1, -1), f"direction must be +1 or -1, got {self.direction}")

    def pulse(self, steer: float) -> float:
        """The pulse for ``steer`` in [-1, 1] (+1 full right), µs."""
        return steering_pulse(steer, self.centre_us, self.min_us, self.max_us, self.direction)


class ThrottleSettings(_Table, frozen=True):
    """The ESC's channel and the pulses the truck drives and brakes with.

    The truck has two longitudinal states (the action's brake bit), so the throttle is
    two absolute pulses rather than a mapped range; an ESC wired the other way round
    just gets a cruise pulse below neutral."""

    channel: int = 1
    """Maestro or PCA9685 channel (the Arduino sketch picks its own pins)."""
    neutral_us: float = 1500.0
    """Pulse the ESC arms on and idles at, sent on connect, µs."""
    min_us: float = 1000.0
    """Shortest pulse ever sent, µs (a safety bound for the two below)."""
    max_us: float = 2000.0
    """Longest pulse ever sent, µs."""
    cruise_us: float = 1560.0
    """Pulse while driving (brake = 0), µs: keep it gentle."""
    brake_us: float = 1500.0
    """Pulse while braked (brake = 1, the watchdog, the e-stop), µs: neutral, or an ESC's brake pulse."""

    def __post_init__(self):
        _require(0 <= self.channel < MAESTRO_CHANNELS, f"channel must be within [0, {MAESTRO_CHANNELS - 1}], got {self.channel}")
        _check_pulse("min_us", self.min_us)
        _check_pulse("max_us", self.max_us)
        _require(self.min_us < self.max_us, f"min_us must be < max_us, got {self.min_us} >= {self.max_us}")
        for name in ("neutral_us", "cruise_us", "brake_us"):
            value = getattr(self, name)
            _require(self.min_us <= value <= self.max_us, f"{name} must be within [min_us, max_us] = [{self.min_us}, {self.max_us}], got {value}")

    def pulse(self, brake: bool) -> float:
        return self.brake_us if brake else self.cruise_us


class MotionSettings(_Table, frozen=True):
    """What dead reckoning and the `Features` assume about the truck's motion."""

    cruise_speed: float = 1.0
    """Speed at the cruise pulse, m/s (measure it): the speed estimate while driving."""
    wheelbase: float = 0.32
    """Axle to axle, m; half of it is the bicycle model's lever arm (`Features.wheelbase_half`)."""
    max_steering: float = 0.4
    """Front-wheel angle at steer = ±1, rad."""
    lane_width: float = 1.0
    """Width of the path the truck follows, m; the corridor is ±half of it around the truck."""

    def __post_init__(self):
        _require(self.cruise_speed >= 0, f"cruise_speed must be >= 0, got {self.cruise_speed}")
        _require(self.wheelbase > 0, f"wheelbase must be > 0, got {self.wheelbase}")
        _require(0 < self.max_steering < math.pi / 2, f"max_steering must be within (0, π/2) rad, got {self.max_steering}")
        _require(self.lane_width > 0, f"lane_width must be > 0, got {self.lane_width}")


_CAMERA_KEYS = {
    "opencv": {"device", "width", "height"},
    "realsense": {"serial", "width", "height", "fps"},
    "replay": {"path", "key"},
}


class CameraSettings(_Table, frozen=True):
    """One camera; its `kind` says which of the other keys apply."""

    kind: str
    """`opencv` (webcam), `realsense` (colour stream) or `replay` (recorded frames)."""
    device: int | str | None = None
    """opencv: device index or path (default 0)."""
    serial: str | None = None
    """realsense: serial number of the camera (default: the first one found)."""
    width: int | None = None
    """opencv, realsense: capture width, px (default: the camera's; realsense 640)."""
    height: int | None = None
    """opencv, realsense: capture height, px (default: the camera's; realsense 480)."""
    fps: int | None = None
    """realsense: frame rate (default 30)."""
    path: str | None = None
    """replay: the .npy/.npz of recorded frames (relative to the settings file)."""
    key: str | None = None
    """replay: the array's name in a .npz (default ``frames``, or its only array)."""

    def __post_init__(self):
        _require(self.kind in CAMERA_KINDS, f"kind must be one of {CAMERA_KINDS}, got {self.kind!r}")
        used = _CAMERA_KEYS[self.kind] | {"kind"}
        stray = sorted(name for name in self.__struct_fields__ if name not in used and getattr(self, name) is not None)
        _require(not stray, f"{', '.join(stray)} not used by kind {self.kind!r} (it takes {', '.join(sorted(_CAMERA_KEYS[self.kind]))})")
        _require(self.kind != "replay" or bool(self.path), "path is required for a replay camera")
        for name in ("width", "height", "fps"):
            value = getattr(self, name)
            _require(value is None or value > 0, f"{name} must be > 0, got {value}")

    def open(self) -> Camera:
        if self.kind == "opencv":
            return OpenCVCamera(0 if self.device is None else self.device, self.width, self.height)
        if self.kind == "realsense":
            return RealSenseCamera(self.serial, self.width or 640, self.height or 480, self.fps or 30)
        assert self.path is not None, "__post_init__ requires a replay camera's path"
        return ReplayCamera(self.path, self.key)


class TruckSettings(_Table, frozen=True):
    """Everything the real truck runs with; loaded by `load_truck_settings`."""

    serial: SerialSettings
    cameras: tuple[CameraSettings, ...]
    """One or more; several are tiled side by side into one frame."""
    steering: SteeringSettings = msgspec.field(default_factory=SteeringSettings)
    throttle: ThrottleSettings = msgspec.field(default_factory=ThrottleSettings)
    motion: MotionSettings = msgspec.field(default_factory=MotionSettings)
    control_hz: float = 5.0
    """Control steps per second."""
    watchdog_s: float = 0.2
    """With no overseer verdict or heartbeat for this long the truck brakes, s. The overseer heartbeats a truck
    every 0.05 s between control steps, so this can be shorter than a control step: 0.2 s brakes within 0.3 s
    even on a busy computer."""
    episode_seconds: float = 120.0
    """An episode ends ("time_limit") after this much wall time, s."""
    frame_size: int = 84
    """Side of the policy's square grayscale frame, px."""
    frame_stack: int = 4
    """Frames per observation, newest last."""
    first_episode: int | None = None
    """First episode id when start_episode() gets no seed (default: Unix time in ms)."""

    def __post_init__(self):
        _require(len(self.cameras) > 0, "cameras: at least one [[cameras]] is required")
        _require(0 < self.control_hz <= 100, f"control_hz must be within (0, 100], got {self.control_hz}")
        _require(self.watchdog_s >= 0.05, f"watchdog_s must be >= 0.05 (the watchdog checks every 20 ms), got {self.watchdog_s}")
        _require(self.episode_seconds > 0, f"episode_seconds must be > 0, got {self.episode_seconds}")
        _require(8 <= self.frame_size <= 512, f"frame_size must be within [8, 512], got {self.frame_size}")
        _require(1 <= self.frame_stack <= 32, f"frame_stack must be within [1, 32], got {self.frame_stack}")
        _require(self.first_episode is None or self.first_episode >= 0, f"first_episode must be >= 0, got {self.first_episode}")
        if self.serial.protocol == "pca9685":
            for name, channel in (("steering", self.steering.channel), ("throttle", self.throttle.channel)):
                _require(channel < PCA9685_CHANNELS, f"{name}.channel must be within [0, {PCA9685_CHANNELS - 1}] on a PCA9685, got {channel}")
        if self.serial.protocol in ("maestro", "pca9685"):
            _require(self.steering.channel != self.throttle.channel, f"steering.channel and throttle.channel must differ, both are {self.steering.channel}")


# -- the settings file ---------------------------------------------------------------


def load_truck_settings(path: str | Path) -> TruckSettings:
    """Read a TOML settings file (see ``deploy/truck.example.toml``); replay paths are
    taken relative to the file. Raises `TruckSettingsError` naming the file and key."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise TruckSettingsError(f"{path}: cannot read the truck settings: {e}") from e
    except tomllib.TOMLDecodeError as e:
        raise TruckSettingsError(f"{path}: not valid TOML: {e}") from e
    try:
        settings = truck_settings_from_dict(data)
    except TruckSettingsError as e:
        raise TruckSettingsError(f"{path}: {e}") from None
    cameras = tuple(_resolve_replay_path(c, path.parent) for c in settings.cameras)
    return msgspec.structs.replace(settings, cameras=cameras)


def truck_settings_from_dict(data: dict) -> TruckSettings:
    """`TruckSettings` from a parsed TOML document (a dict of tables)."""
    try:
        return msgspec.convert(data, TruckSettings)
    except msgspec.ValidationError as e:
        raise TruckSettingsError(_explain(e, data)) from None


def dump_truck_settings(settings: TruckSettings) -> str:
    """The TOML text that `load_truck_settings` reads back as `settings` (unset keys omitted)."""
    lines: list[str] = []
    _dump_table(msgspec.to_builtins(settings), "", lines)
    return "\n".join(lines).strip() + "\n"


def _resolve_replay_path(camera: CameraSettings, base: Path) -> CameraSettings:
    if camera.kind != "replay" or camera.path is None or Path(camera.path).is_absolute():
        return camera
    return msgspec.structs.replace(camera, path=str(base / camera.path))


# -- errors in the settings' words -------------------------------------------------------

# msgspec says where an error is as a path after the message: "... - at `$.cameras[0].kind`".
_AT = re.compile(r"(?P<what>.*?)(?: - at `\$(?P<path>[^`]*)`)?", re.S)
_STEP = re.compile(r"\.(\w+)|\[(\d+)\]")
_UNKNOWN = re.compile(r"Object contains unknown field `(\w+)`")
_MISSING = re.compile(r"Object missing required field `(\w+)`")
# msgspec's names of what it expected, as a TOML file spells them.
_TOML_WORDS = {"`object`": "a table", "`array`": "an array", " | null": "", "`": ""}


def _explain(error: msgspec.ValidationError, data: dict) -> str:
    """msgspec's error as the key in dotted form, what was wrong and what the key takes."""
    m = _AT.fullmatch(str(error))
    assert m is not None, "the pattern matches any text"
    steps: list[str | int] = [name or int(index) for name, index in _STEP.findall(m["path"] or "")]
    where, what = _dotted(steps), m["what"]
    if isinstance(error.__cause__, ValueError):  # a check in __post_init__: it names the field
        return f"{where}.{what}" if where else what
    if unknown := _UNKNOWN.fullmatch(what):
        takes = ", ".join(_table_at(steps).__struct_fields__)
        return f"unknown key {_dotted([*steps, unknown[1]])}; {where or 'the top level'} takes {takes}"
    if missing := _MISSING.fullmatch(what):
        return f"missing key {_dotted([*steps, missing[1]])}"
    for word, toml in _TOML_WORDS.items():
        what = what.replace(word, toml)
    return f"{where or 'the settings'}: {what[:1].lower()}{what[1:]} {_value_at(data, steps)!r}"


def _dotted(steps: list[str | int]) -> str:
    """``["cameras", 0, "path"]`` as ``cameras[0].path``."""
    out = ""
    for step in steps:
        out += f"[{step}]" if isinstance(step, int) else f".{step}" if out else step
    return out


def _table_at(steps: list[str | int]) -> type[_Table]:
    """The struct of the table at `steps` (a list index steps into a tuple's items)."""
    tp: typing.Any = TruckSettings
    for step in steps:
        if isinstance(step, int):
            (tp,) = (a for a in typing.get_args(tp) if a is not Ellipsis)
        else:
            tp = {f.name: f.type for f in msgspec.structs.fields(tp)}[step]
    return tp


def _value_at(data, steps: list[str | int]):
    for step in steps:
        data = data[step]
    return data


# -- writing -------------------------------------------------------------------------------


def _dump_table(table: dict, where: str, lines: list[str]) -> None:
    """`table`'s keys as TOML: its scalars first, then its tables and arrays of tables."""
    # TOML has no null: an unset optional key is left out.
    lines.extend(f"{k} = {_toml_value(v)}" for k, v in table.items() if v is not None and not isinstance(v, (dict, tuple)))
    for name, value in table.items():
        key = f"{where}.{name}" if where else name
        array = isinstance(value, tuple)  # to_builtins keeps a tuple of tables a tuple
        for item in value if array else [value] if isinstance(value, dict) else []:
            lines.extend(["", f"[[{key}]]" if array else f"[{key}]"])
            _dump_table(item, key, lines)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)  # Python's int and float literals are TOML's
    return json.dumps(value)  # a JSON string is a TOML basic string
