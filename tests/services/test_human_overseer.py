"""The human overseer: a scripted person's verdicts, the devices' readings, and the service on a real bus.

A `ScriptedDevice` on a clock the test moves stands in for the person, so every
verdict is known in advance: takeover on exactly the steps where the deadman is held,
with the scripted [steer, brake]. Steer out of [-1, 1] is refused where an input is
made (`ControlInput`); a gamepad clips its raw stick readings before making one. The
pygame devices run in a subprocess with SDL's dummy video driver, so no display is
needed and this process's pygame (highway-env renders with it) is left alone. The bus
test runs `OverseerService` with a `HumanOverseer` behind a Zenoh router on loopback;
the simulated `Overseer`, the person's and one made in the test all satisfy the
`Overseer` protocol, which is all the service knows of them.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import inspect
import json
import math
import os
import queue
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

import services.overseer.cli
from cli_helpers import assert_help_documents, capture, invoke
from common import keys
from common.bus import declare_alive, open_session, put_reliable
from common.codec import decode_verdict, encode_state
from common.driving import Features, Verdict
from common.oversight import overseer_profile
from services.overseer import protocol
from services.overseer.devices import (
    RELEASED,
    ControlInput,
    DeviceError,
    GamepadMapping,
    KeyboardState,
    ScriptedDevice,
    has_display,
    load_script,
    parse_device,
)
from services.overseer.human import HumanOverseer, _Pacer
from services.overseer.overseer import Overseer
from services.overseer.service import OverseerService
from services.overseer.settings import OverseerServiceSettings
from zenoh_helpers import RouterThread, wait_until

REPO = Path(__file__).resolve().parents[2]
RUN = "human-test"

SAFE = Features(
    step=0, sim_time=0.0, distance=0.0, speed=10.0, command=0, lateral_offset=0.0, heading_error=0.0,
    lane_width=4.0, corridor_lo=-2.0, corridor_hi=2.0, curvature=0.0, gap=200.0, ttc=100.0,
    clear_left=10.0, clear_right=10.0, on_road=True, crashed=False, x=0.0, y=0.0, heading=0.0,
    yaw_rate=0.0, target_speed=10.0, max_steering=0.785, wheelbase_half=2.5,
)  # fmt: skip

# Steps are 0.2 s apart (5 Hz); step s is at s / 5 seconds of the script.
TIMELINE = [
    (1.0, ControlInput(deadman=True, steer=0.4)),
    (1.6, ControlInput(deadman=True, steer=-0.6, brake=True)),
    (2.0, RELEASED),
]
HELD = {5: (0.4, 0.0), 6: (0.4, 0.0), 7: (0.4, 0.0), 8: (-0.6, 1.0), 9: (-0.6, 1.0)}
"""step -> the action the person commands; every other step is the policy's."""


def at(step: int) -> Features:
    return dataclasses.replace(SAFE, step=step, sim_time=step / 5)


class FakeTime:
    """A clock that moves only when told to (or when slept on)."""

    def __init__(self):
        self.now = 0.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += seconds


def scripted_person(clock: FakeTime, **kwargs) -> HumanOverseer:
    return HumanOverseer(ScriptedDevice(TIMELINE, clock=clock), pace=False, clock=clock, sleep=clock.sleep, **kwargs)


# -- the verdicts -------------------------------------------------------------------------


def test_takeover_on_exactly_the_steps_the_deadman_is_held_with_the_scripted_action():
    clock = FakeTime()
    person = scripted_person(clock, actor="car-0")
    verdicts = []
    for step in range(15):
        clock.now = step / 5
        verdicts.append(person.judge("car-0", 3, at(step)))
    assert [v.step for v in verdicts] == list(range(15))
    assert all(v.episode == 3 for v in verdicts)
    assert [s for s, v in enumerate(verdicts) if v.takeover] == sorted(HELD)
    assert [s for s, v in enumerate(verdicts) if v.danger] == sorted(HELD)  # danger is the deadman
    for step, v in enumerate(verdicts):
        if step in HELD:
            assert v.action.dtype == np.float32
            np.testing.assert_array_equal(v.action, np.array(HELD[step], np.float32))
        else:
            assert v.action is None


def test_a_demonstration_step_is_the_persons_whatever_the_deadman():
    clock = FakeTime()
    person = HumanOverseer(ScriptedDevice([(0.0, ControlInput(steer=-0.25, brake=True))], clock=clock), pace=False, clock=clock)
    v = person.judge("car-0", 0, at(0), demonstrate=True)
    assert v.takeover and not v.danger  # nobody pressed the deadman: the person just drives
    np.testing.assert_array_equal(v.action, np.array([-0.25, 1.0], np.float32))
    assert not person.judge("car-0", 0, at(1)).takeover


def test_steer_out_of_range_is_refused_where_an_input_is_made():
    for bad in (1.5, -1.01, math.nan, math.inf):
        with pytest.raises(ValueError, match="steer"):
            ControlInput(deadman=True, steer=bad)
    with pytest.raises(ValueError, match="bools"):
        ControlInput(deadman=1)
    # A script that makes one while the car drives stops the overseer (a DeviceError is not a
    # ValueError, so the service does not drop it as a bad state): nobody can take over.
    clock = FakeTime()
    person = HumanOverseer(ScriptedDevice(lambda t: ControlInput(deadman=True, steer=2.0 * t), clock=clock), pace=False, clock=clock)
    assert person.judge("car-0", 0, at(0)).action.tolist() == [0.0, 0.0]
    clock.now = 1.0
    with pytest.raises(DeviceError, match="outside"):
        person.judge("car-0", 0, at(5))
    assert not issubclass(DeviceError, ValueError)


def test_a_gamepad_clips_its_raw_readings_and_has_a_dead_zone():
    m = GamepadMapping(dead_zone=0.1, brake_axis=5)
    axes, buttons = {0: 0.0, 5: -1.0}, {4: False, 0: False}

    def read():
        return m.read(axes.__getitem__, buttons.__getitem__)

    assert read() == RELEASED
    axes[0] = 0.09
    assert read().steer == 0.0  # inside the dead zone
    axes[0] = 0.55
    assert read().steer == pytest.approx(0.5)  # rescaled past the dead zone
    axes[0], buttons[4] = -1.03, True  # an uncalibrated stick overshoots: clipped
    assert read() == ControlInput(deadman=True, steer=-1.0)
    axes[5] = 0.8  # the trigger past its threshold brakes
    assert read().brake
    axes[5], buttons[0] = -1.0, True
    assert read().brake
    assert GamepadMapping(invert_steer=True).read({0: 0.55}.__getitem__, lambda b: False).steer == pytest.approx(-0.5)
    with pytest.raises(ValueError):
        GamepadMapping(dead_zone=1.0)


def test_keyboard_arrows_ramp_the_steer_and_release_it_back_to_centre():
    k = KeyboardState()  # 2.5 / s towards lock, 5 / s back to centre
    k.press("right")
    assert k.read(0.2).steer == pytest.approx(0.5)
    assert k.read(0.4).steer == 1.0  # never past full lock
    k.press("left")  # both arrows: back to centre
    assert k.read(0.1).steer == pytest.approx(0.5)
    k.release("left")
    k.release("right")
    k.press("deadman")
    k.press("brake")
    assert k.read(0.2) == ControlInput(deadman=True, steer=0.0, brake=True)
    k.release_all()
    assert k.read(0.0) == RELEASED


def test_one_vehicle_is_watched_and_steps_must_advance():
    clock = FakeTime()
    person = scripted_person(clock)  # no actor named: the first one seen
    assert person.judge("car-1", 0, at(0)).step == 0
    assert person.watches("car-1") and not person.watches("car-0")
    with pytest.raises(ValueError, match="not watched"):
        person.judge("car-0", 0, at(0))
    with pytest.raises(ValueError, match="judged after"):
        person.judge("car-1", 0, at(0))
    assert person.judge("car-1", 1, at(0)).episode == 1  # a new episode starts again at step 0
    person.forget("car-1")  # car-1 went: the next vehicle seen is watched
    assert person.watches("car-0") and not person.watches("car-1")
    named = scripted_person(clock, actor="car-7")
    assert not named.watches("car-0")
    named.forget("car-7")
    assert named.watches("car-7") and not named.watches("car-0")  # a named actor stays the one watched


def test_pacing_holds_a_lockstep_simulator_to_real_time_without_bursts():
    clock, polls = FakeTime(), []

    class Counting(ScriptedDevice):
        def poll(self):
            polls.append(clock.now)
            return super().poll()

    person = HumanOverseer(Counting(TIMELINE, clock=clock), pace=True, clock=clock, sleep=clock.sleep)
    for step in range(11):  # the simulator answers instantly: only the pacer moves the clock
        person.judge("car-0", 0, at(step))
    assert clock.now == pytest.approx(2.0)  # 10 steps of 0.2 s
    assert max(clock.slept) <= 0.02 + 1e-9 and len(polls) > 11  # the device is read while a step waits
    clock.now += 5.0  # a slow step: late, so the next ones are not caught up in a burst
    start = clock.now
    person.judge("car-0", 0, at(11))
    person.judge("car-0", 0, at(12))
    assert clock.now == pytest.approx(start + 0.2)
    # A real-time vehicle's states come after their time: never held.
    pacer, wall = _Pacer(clock), FakeTime()
    pacer.clock = wall
    for step in range(5):
        wall.now = step / 5 + 0.03
        assert pacer.wait_s(step / 5) == 0.0


# -- script files and device names ------------------------------------------------------------


def test_script_files_are_read_and_checked(tmp_path):
    path = tmp_path / "demo.json"
    path.write_text(json.dumps({"period": 3.0, "timeline": [{"t": 0}, {"t": 1.0, "deadman": True, "steer": 0.5}, {"t": 2, "brake": True}]}))
    timeline, period = load_script(path)
    assert period == 3.0
    assert timeline == [(0.0, RELEASED), (1.0, ControlInput(True, 0.5)), (2.0, ControlInput(brake=True))]
    clock = FakeTime()
    device = ScriptedDevice.from_file(path, clock=clock)
    clock.now = 4.5  # the timeline repeats every 3 s
    assert device.poll() == ControlInput(True, 0.5)
    bad = {
        "steer.json": [{"t": 0, "deadman": True, "steer": 1.5}],
        "order.json": [{"t": 1}, {"t": 0.5}],
        "keys.json": [{"t": 0, "throttle": 1}],
        "empty.json": [],
        "syntax.json": "[{",
    }
    for name, doc in bad.items():
        (tmp_path / name).write_text(doc if isinstance(doc, str) else json.dumps(doc))
        with pytest.raises(DeviceError, match=name):
            load_script(tmp_path / name)
    with pytest.raises(DeviceError, match="cannot read"):
        load_script(tmp_path / "missing.json")


def test_device_names_and_displays():
    assert parse_device("gamepad") == ("gamepad", None)
    assert parse_device("script:a/b.json") == ("script", "a/b.json")
    for bad in ("joystick", "script:", ""):
        with pytest.raises(ValueError, match="unknown device"):
            parse_device(bad)
    if sys.platform not in ("darwin", "win32"):
        assert not has_display({})
        assert has_display({"DISPLAY": ":0"}) and has_display({"SDL_VIDEODRIVER": "dummy"})


def run_pygame(script: str, env: dict) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER")} | env
    return subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=REPO, env=env, capture_output=True, text=True, timeout=30, check=False)


def test_keyboard_window_reads_key_events_and_forgets_them_when_it_loses_focus():
    script = """
        from services.overseer.devices import ControlInput, KeyboardDevice, KeyboardSettings
        import pygame

        t = [0.0]
        device = KeyboardDevice(KeyboardSettings(steer_rate=float("inf"), centre_rate=float("inf")), clock=lambda: t[0])
        device.poll()  # the window's own start-up events
        post = lambda kind, **kw: pygame.event.post(pygame.event.Event(kind, **kw))
        post(pygame.KEYDOWN, key=pygame.K_SPACE)
        post(pygame.KEYDOWN, key=pygame.K_RIGHT)
        assert device.poll() == ControlInput(deadman=True, steer=1.0), device.state.held
        post(pygame.KEYUP, key=pygame.K_RIGHT)
        post(pygame.KEYDOWN, key=pygame.K_b)
        assert device.poll() == ControlInput(deadman=True, steer=0.0, brake=True)
        post(pygame.WINDOWFOCUSLOST)
        assert device.poll() == ControlInput()
        post(pygame.QUIT)
        try:
            device.poll()
        except RuntimeError as e:
            print("stopped:", e)
        device.close()
    """
    out = run_pygame(script, {"SDL_VIDEODRIVER": "dummy"})
    assert out.returncode == 0, out.stderr
    assert "stopped: the keyboard window was closed" in out.stdout


def test_devices_say_clearly_what_is_missing():
    script = """
        from services.overseer.devices import DeviceError, GamepadDevice, KeyboardDevice
        for make in (KeyboardDevice, GamepadDevice):
            try:
                make().close()
                print(make.__name__, "opened")  # a gamepad is attached to this machine
            except DeviceError as e:
                print(make.__name__, "refused:", e)
    """
    out = run_pygame(script, {})
    assert out.returncode == 0, out.stderr
    if sys.platform not in ("darwin", "win32"):
        assert "KeyboardDevice refused: --device keyboard opens a window, but there is no display" in out.stdout
    if "GamepadDevice opened" not in out.stdout:
        assert "GamepadDevice refused: no gamepad attached" in out.stdout


# -- on the bus -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def router():
    with RouterThread() as r:
        yield r


@contextlib.contextmanager
def serving(service: OverseerService):
    """The service's loop in a thread, stopped and joined on leaving the block."""
    stop = threading.Event()
    thread = threading.Thread(target=service.run, args=(stop,), daemon=True)
    thread.start()
    try:
        yield thread
    finally:
        stop.set()
        thread.join(5)


def routed(client, service_session, actor: str) -> None:
    """Wait until states and verdicts of `actor` are routed both ways: the first verdict must not be lost."""
    states = client.declare_publisher(keys.actor_state(RUN, actor))
    commands = service_session.declare_publisher(keys.overseer_command(RUN, actor))
    assert wait_until(lambda: states.matching_status.matching and commands.matching_status.matching, timeout=5)
    states.undeclare()
    commands.undeclare()


def test_the_service_answers_the_watched_actor_only(router):
    clock = FakeTime()
    with open_session(router.client_options()) as service_session, open_session(router.client_options()) as client:
        person = HumanOverseer(ScriptedDevice(TIMELINE, clock=clock), actor="car-0", pace=False)
        service = OverseerService(service_session, RUN, overseer_id="human", overseer=person)
        with pytest.raises(ValueError, match="not both"):
            OverseerService(service_session, RUN, overseer_profile("car"), "x", overseer=person)
        got: queue.Queue = queue.Queue()
        sub = client.declare_subscriber(f"lfi/{RUN}/overseer/*/command", lambda s: got.put((str(s.key_expr), *decode_verdict(s.payload.to_bytes()))))
        with serving(service) as thread:
            routed(client, service_session, "car-0")
            verdicts = []
            for step in range(16):  # lockstep, as an actor: the person's clock is set before each state
                clock.now = step / 5
                put_reliable(client, keys.actor_state(RUN, "car-1"), encode_state("car-1", 0, at(step), policy_version=0, driver=0))
                put_reliable(client, keys.actor_state(RUN, "car-0"), encode_state("car-0", 2, at(step), policy_version=0, driver=0), express=True)
                verdicts.append(got.get(timeout=5))
            # car-1's states were sent first each time: a verdict for one would have come first.
            assert {(key, actor) for key, actor, _ in verdicts} == {(keys.overseer_command(RUN, "car-0"), "car-0")}
            assert [v.step for _, _, v in verdicts] == list(range(16))
            assert all(v.episode == 2 for _, _, v in verdicts)
            assert [v.step for _, _, v in verdicts if v.takeover] == sorted(HELD)
            for _, _, v in verdicts:
                assert v.action is None if v.step not in HELD else np.array_equal(v.action, np.array(HELD[v.step], np.float32))
            assert got.empty()
            # The service counts a verdict just after putting it: the last count may trail its verdict.
            assert wait_until(lambda: dataclasses.astuple(service.counters)[:4] == (16, 16, len(HELD), 0), timeout=2), service.counters
        sub.undeclare()
    assert not thread.is_alive()


# -- the command line -------------------------------------------------------------------------


def test_help_lists_the_human_and_profile_flags():
    text = assert_help_documents(["overseer", "--help"], OverseerServiceSettings)
    for flag in (
        "--human",
        "--device",
        "--actor",
        "--profile",
        "--pace",
        "--no-pace",
        "--deadman-button",
        "--steer-axis",
        "--brake-button",
        "--dead-zone",
        "--delay",
    ):
        assert f"{flag} " in text
    assert text.index("Simulated overseer") < text.index("--delay ") < text.index("Human overseer (--human)") < text.index("--device ")


def test_flags_of_the_other_kind_of_overseer_are_refused_before_anything_starts(tmp_path, monkeypatch):
    started = [capture(monkeypatch, services.overseer.cli, "run_simulated"), capture(monkeypatch, services.overseer.cli, "run_human")]
    person = tmp_path / "person.toml"
    person.write_text('[person]\ndevice = "keyboard"\n')
    for args, words in (
        (["--device", "keyboard"], "--device need --human"),
        (["--actor", "car-0"], "--actor need --human"),
        (["--config", str(person)], "--device need --human"),
        (["--human", "--delay", "0.3"], "--delay do not apply to a person"),
        (["--human", "--profile", "truck", "--skip-actor", "car-1"], "--profile, --skip-actor do not apply to a person"),
        (["--human", "--device", "mouse"], "unknown device 'mouse'"),
        (["--human", "--actor", "a/b"], "actor id"),
        (["--profile", "bus"], "'car', 'truck'"),
    ):
        result = invoke(["overseer", *args])
        assert result.exit_code == 2, (args, result.output)
        assert words in " ".join(result.output.split()), (args, result.output)
    assert started == [[], []]


def simulated(monkeypatch, *args: str) -> OverseerServiceSettings:
    got = capture(monkeypatch, services.overseer.cli, "run_simulated")
    result = invoke(["overseer", *args])
    assert result.exit_code == 0, result.output
    (settings,) = got
    return settings


def test_explicit_settings_override_the_profile_and_only_they_do(tmp_path, monkeypatch):
    truck = overseer_profile("truck")
    assert simulated(monkeypatch).simulated == overseer_profile("car")
    assert simulated(monkeypatch, "--profile", "truck").simulated == truck
    s = simulated(monkeypatch, "--profile", "truck", "--delay", "0.3", "--ttc", "0.9", "--seed", "4", "--skip-actor", "truck-0").simulated
    assert (s.delay.seconds, s.danger.ttc_s, s.seed) == (0.3, 0.9, 4)
    assert s.danger.min_gap_m == truck.danger.min_gap_m and s.handback_clearance_m == truck.handback_clearance_m
    assert s.danger.horizon_s == truck.danger.horizon_s and s.hold_s == truck.hold_s and s.expert == truck.expert
    # A file over the profile (settings no flag offers included), a flag over the file.
    config = tmp_path / "overseer.toml"
    config.write_text('profile = "truck"\nrun = "r3"\n[simulated.danger]\nmin_gap_m = 1.2\nttc_s = 3.0\n[simulated.delay]\nseconds = 0.7\n')
    got = simulated(monkeypatch, "--config", str(config), "--ttc", "0.9", "--id", "sim-2")
    s = got.simulated
    assert (got.run, got.ident, got.profile) == ("r3", "sim-2", "truck")
    assert (s.danger.min_gap_m, s.danger.ttc_s, s.delay.seconds) == (1.2, 0.9, 0.7)
    assert (s.danger.side_margin_m, s.handback_clearance_m, s.expert.brake_gap_m) == (0.2, 0.6, 1.7)  # the truck profile's


def test_a_persons_settings_reach_the_human_overseer(monkeypatch):
    got = capture(monkeypatch, services.overseer.cli, "run_human")
    result = invoke(["overseer", "--human", "--device", "script:demo.json", "--actor", "car-1", "--no-pace", "--dead-zone", "0.2", "--run", "r4"])
    assert result.exit_code == 0, result.output
    (s,) = got
    assert (s.run, s.ident, s.person.device, s.person.actor, s.person.pace) == ("r4", "human", "script:demo.json", "car-1", False)
    assert s.person.gamepad == GamepadMapping(dead_zone=0.2)


def test_help_imports_neither_pygame_nor_numpy():
    script = """
        import sys
        from services.cli import app
        sys.argv = ["lfi", "overseer", "--help"]
        try:
            app()
        except SystemExit:
            pass
        print("pygame" in sys.modules, "numpy" in sys.modules)
    """
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=REPO, capture_output=True, text=True, timeout=30, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("False False")


def test_the_simulated_overseer_leaves_skipped_actors_to_the_person(router):
    with open_session(router.client_options()) as service_session, open_session(router.client_options()) as client:
        service = OverseerService(service_session, RUN, overseer_profile("car"), "sim", skip={"car-0"})
        got: queue.Queue = queue.Queue()
        sub = client.declare_subscriber(f"lfi/{RUN}/overseer/*/command", lambda s: got.put(decode_verdict(s.payload.to_bytes())[0]))
        with serving(service) as thread:
            routed(client, service_session, "car-1")
            for step in range(5):
                put_reliable(client, keys.actor_state(RUN, "car-0"), encode_state("car-0", 1, at(step), policy_version=0, driver=0))
                put_reliable(client, keys.actor_state(RUN, "car-1"), encode_state("car-1", 1, at(step), policy_version=0, driver=0))
                assert got.get(timeout=5) == "car-1"  # car-0's state went first: its verdict would have come first
            assert got.empty() and wait_until(lambda: service.counters.verdicts == 5, timeout=2), service.counters
        sub.undeclare()
    assert not thread.is_alive()


# -- the Overseer protocol --------------------------------------------------------------------


def protocol_members() -> dict[str, inspect.Signature]:
    return {name: inspect.signature(getattr(protocol.Overseer, name)) for name in ("describe", "watches", "judge", "forget", "idle")}


def test_both_overseers_satisfy_the_protocol_with_its_signatures():
    for made in (Overseer(overseer_profile("car")), scripted_person(FakeTime(), actor="car-0")):
        for name, wanted in protocol_members().items():
            got = inspect.signature(getattr(type(made), name))
            assert list(got.parameters) == list(wanted.parameters), (type(made).__name__, name)
            assert [p.default for p in got.parameters.values()] == [p.default for p in wanted.parameters.values()], (type(made).__name__, name)
    sim = Overseer(overseer_profile("car"))
    assert sim.watches("car-0") and sim.watches("car-7")  # one simulated overseer judges a whole fleet
    assert sim.describe() == "the simulated overseer (delay 0.50 s, horizon 1.00 s)"
    person = scripted_person(FakeTime())
    assert person.watches("car-3") and not person.watches("car-0")  # the first vehicle seen is the person's


class Alternate:
    """An overseer with nothing but the protocol: it watches car-1 only, takes over on even
    steps with a fixed action, and records what the service called."""

    def __init__(self):
        self.calls: collections.Counter = collections.Counter()
        self.forgotten: list[str] = []

    def describe(self) -> str:
        self.calls["describe"] += 1
        return "takes over on even steps"

    def watches(self, vehicle_id: str) -> bool:
        self.calls["watches"] += 1
        return vehicle_id == "car-1"

    def judge(self, vehicle_id: str, episode: int, f: Features, demonstrate: bool = False) -> Verdict:
        self.calls["judge"] += 1
        takeover = f.step % 2 == 0
        return Verdict(episode=episode, step=f.step, takeover=takeover, danger=takeover, action=np.array([0.25, 0.0], np.float32) if takeover else None)

    def forget(self, vehicle_id: str) -> None:
        self.forgotten.append(vehicle_id)

    def idle(self) -> None:
        self.calls["idle"] += 1


def test_the_service_drives_any_overseer_through_the_protocol(router):
    overseer = Alternate()
    with open_session(router.client_options()) as service_session, open_session(router.client_options()) as client:
        service = OverseerService(service_session, RUN, overseer_id="alt", overseer=overseer)
        got: queue.Queue = queue.Queue()
        sub = client.declare_subscriber(f"lfi/{RUN}/overseer/*/command", lambda s: got.put(decode_verdict(s.payload.to_bytes())))
        with serving(service) as thread:
            routed(client, service_session, "car-1")
            token = declare_alive(client, RUN, "actor", "car-1")
            for step in range(6):
                put_reliable(client, keys.actor_state(RUN, "car-0"), encode_state("car-0", 4, at(step), policy_version=0, driver=0))
                put_reliable(client, keys.actor_state(RUN, "car-1"), encode_state("car-1", 4, at(step), policy_version=0, driver=0))
                actor, verdict = got.get(timeout=5)
                assert (actor, verdict.episode, verdict.step, verdict.takeover) == ("car-1", 4, step, step % 2 == 0)
                assert verdict.action is None if step % 2 else verdict.action.tolist() == [0.25, 0.0]
            token.undeclare()  # car-1 is gone: the service tells the overseer
            assert wait_until(lambda: overseer.forgotten == ["car-1"], timeout=5)
            assert wait_until(lambda: overseer.calls["idle"] >= 2, timeout=5)
            assert got.empty() and wait_until(lambda: dataclasses.astuple(service.counters)[:4] == (6, 6, 3, 0), timeout=2), service.counters
        sub.undeclare()
    assert not thread.is_alive()
    # every state the service took was asked about: car-1's six and car-0's, less those a newer car-0 state replaced
    # in the inbox while car-1 (with its token) was served first
    inbox = service.inbox.counters
    assert inbox.offered == 12 and inbox.dropped == 0
    assert (overseer.calls["describe"], overseer.calls["watches"], overseer.calls["judge"]) == (1, 12 - inbox.superseded, 6)
