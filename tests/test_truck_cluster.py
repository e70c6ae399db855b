"""The truck as an actor, as separate processes over a real Zenoh router on loopback.

- The real-truck backend (`lfi actor --backend truck`) drives a pseudo-terminal that
  plays its servo controller (the Arduino line protocol) and a replay camera: once the
  overseer is killed, the brake line must reach the "controller" within the watchdog
  time.
- A pybullet truck actor joins a truck run (its learner has the four command branches;
  a highway run shares the router), drives a sync iteration under the simulated
  overseer, its segments reach the learner and it picks up new weights; then a second,
  real-time truck actor joins the same run.
"""

from __future__ import annotations

import json
import os
import re
import select
import signal
import threading
import time
import tomllib
import tty

import numpy as np

from cluster_helpers import Cluster
from common import keys
from common.bus import open_session, put_reliable
from services.learner.dataset import SegmentStore

WATCHDOG_S = 0.4
CRUISE, BRAKE, CENTRE = 1560, 1500, 1500

TRUCK_TOML = """\
control_hz = 5.0
watchdog_s = {watchdog}
episode_seconds = 120.0

[serial]
port = "{port}"
protocol = "arduino"

[steering]
channel = 0
centre_us = {centre}.0
min_us = 1100.0
max_us = 1900.0
direction = 1

[throttle]
channel = 1
neutral_us = 1500.0
min_us = 1300.0
max_us = 1700.0
cruise_us = {cruise}.0
brake_us = {brake}.0

[motion]
cruise_speed = 1.0
wheelbase = 0.32
max_steering = 0.4
lane_width = 1.0

[[cameras]]
kind = "replay"
path = "frames.npy"
"""


class PtyController:
    """The servo controller's end of a pseudo-terminal: every line the truck writes, with its arrival time."""

    def __init__(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self.lines: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self):
        buf = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.02)
            if not ready:
                continue
            try:
                buf += os.read(self.master, 4096)
            except OSError:
                return
            now = time.monotonic()
            *complete, buf = buf.split(b"\n")
            self.lines.extend((now, line.decode("ascii", "replace")) for line in complete)

    def throttle_after(self, t: float) -> list[tuple[float, int, int]]:
        out = []
        for at, line in list(self.lines):
            m = re.fullmatch(r"S(\d+) T(\d+)", line)
            if m and at >= t:
                out.append((at, int(m.group(1)), int(m.group(2))))
        return out

    def close(self):
        self._stop.set()
        self._thread.join(2)
        os.close(self.master)
        os.close(self.slave)


def truck_learner_args(backend: str, iterations: int, minutes: float, bc_minutes: float, *extra: str) -> list[str]:
    return [
        "--backend", backend, "--policy", "subgoal", "--collect", "lbb", "--k", "3", "--seed", "3",
        "--iterations", str(iterations), "--minutes-per-iteration", str(minutes), "--bc-minutes", str(bc_minutes),
        "--bc-steps", "4", "--train-steps", "3", "--batch-size", "8", "--threads", "1", *extra,
    ]  # fmt: skip


def test_the_real_truck_backend_brakes_within_its_watchdog_time_when_the_overseer_dies(tmp_path):
    controller = PtyController()
    try:
        np.save(tmp_path / "frames.npy", np.random.default_rng(0).integers(0, 256, (6, 48, 64, 3), dtype=np.uint8))
        settings = tmp_path / "truck.toml"
        settings.write_text(TRUCK_TOML.format(watchdog=WATCHDOG_S, port=controller.port, centre=CENTRE, cruise=CRUISE, brake=BRAKE))
        with Cluster(tmp_path, "hw") as c:
            c.start("learner", "learner", *truck_learner_args("truck", 2, 0.5, 1.0))
            c.start("overseer", "overseer", "--profile", "truck")
            c.start("truck", "actor", "--id", "truck-0", "--backend", "truck", "--settings", str(settings), "--policy", "subgoal")
            c.wait_for_log("truck", r"iteration 0: demonstrate for", 60)
            # the expert demonstrates: the truck cruises
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and sum(t == CRUISE for _, _, t in controller.throttle_after(0)) < 5:
                time.sleep(0.05)
            assert sum(t == CRUISE for _, _, t in controller.throttle_after(0)) >= 5, controller.lines[-10:]
            killed_at = time.monotonic()
            c.kill("overseer", signal.SIGKILL)
            deadline = killed_at + 5
            while time.monotonic() < deadline and not [x for x in controller.throttle_after(killed_at) if x[2] == BRAKE]:
                time.sleep(0.01)
            after = controller.throttle_after(killed_at)
            braked = [at for at, steer, throttle in after if throttle == BRAKE and steer == CENTRE]
            assert braked, after
            latency = braked[0] - killed_at
            # The last verdict came at most one control step (0.2 s) before the kill, so the
            # brake is due within the watchdog time of the kill, plus scheduling slack.
            assert latency <= WATCHDOG_S + 0.15, latency
            time.sleep(1.0)
            # and it stays braked: nothing but brake lines since
            assert all(t == BRAKE for _, _, t in controller.throttle_after(braked[0])), controller.throttle_after(braked[0])
            assert "no verdict" in c.log("truck") or "watchdog" in c.log("truck")
    finally:
        controller.close()
    print(f"brake {1e3 * latency:.0f} ms after the overseer was killed (watchdog {1e3 * WATCHDOG_S:.0f} ms)")


def test_a_pybullet_truck_joins_a_truck_run_beside_a_highway_run_and_a_realtime_truck_follows(tmp_path):
    with Cluster(tmp_path, "trk", secure=False) as c:  # a secured router serves the one run its secrets are for
        # A highway run on the same router: its own run name, learner, overseer and car.
        hw = ["--run", "hw"]
        c.start("hw-learner", "learner", *hw, "--scenario", "racetrack", *truck_learner_args("highway", 2, 0.2, 0.2)[2:])
        c.start("hw-overseer", "overseer", *hw)
        c.start("hw-car", "actor", *hw, "--id", "car-0", "--scenario", "racetrack", "--policy", "subgoal")
        # The truck run: four command branches, the truck overseer profile.
        c.start("learner", "learner", *truck_learner_args("truck-sim", 4, 0.3, 0.3))
        c.start("overseer", "overseer", "--profile", "truck")
        c.start("truck-0", "actor", "--id", "truck-0", "--seed", "11", "--backend", "truck-sim", "--policy", "subgoal")
        c.wait_for_log("learner", r"iteration 1: [\d.]+ m without intervention \(1 actors\)", 240)
        assert re.search(r"now driving version [12]\b", c.log("truck-0")), c.log("truck-0")[-2000:]
        # The stand-in for the hardware: the same simulator on the wall clock, never waiting
        # for the network. The lockstep truck finishes an iteration in about a second, less
        # than a process takes to start, so the learner is held (SIGSTOP) until the second
        # truck is on the bus: it must find the run still going.
        c.procs["learner"].send_signal(signal.SIGSTOP)
        try:
            c.start("truck-rt", "actor", "--id", "truck-rt", "--seed", "12", "--backend", "truck-sim", "--realtime", "--policy", "subgoal")
            c.wait_for_log("truck-rt", r"drives truck-sim \(real time", 60)
        finally:
            c.procs["learner"].send_signal(signal.SIGCONT)
        assert c.wait("learner", 300) == 0, c.log("learner")[-3000:]
        assert c.wait("hw-learner", 120) == 0, c.log("hw-learner")[-3000:]
        rt_log = c.log("truck-rt")
    assert "drives truck-sim (real time, 4 commands" in rt_log
    assert re.search(r"now driving version \d+", rt_log), rt_log[-2000:]
    lines = [json.loads(x) for x in (c.runs_dir / "trk" / "metrics.jsonl").read_text().splitlines()]
    assert [line["iteration"] for line in lines] == [0, 1, 2, 3]
    assert lines[1]["actors"] == 1 and lines[-1]["actors"] == 2, [line["actors"] for line in lines]
    with SegmentStore(c.runs_dir / "trk" / "dataset") as store:
        segs = list(store.segments())
    by_actor = {a: [s for s in segs if s.actor_id == a] for a in ("truck-0", "truck-rt")}
    assert by_actor["truck-0"] and by_actor["truck-rt"], {a: len(v) for a, v in by_actor.items()}
    assert all(s.mode == "lbb" for s in by_actor["truck-rt"])  # it joined after the demonstrations
    commands = {int(cmd) for s in segs for cmd in s.command}
    assert commands <= {0, 1, 2, 3} and len(commands) >= 2  # mixed scenarios: several of the four commands
    assert max(int(v) for s in by_actor["truck-rt"] for v in s.policy_version) >= 2
    with SegmentStore(c.runs_dir / "hw" / "dataset") as store:
        assert {s.actor_id for s in store.segments()} == {"car-0"}  # the two runs never mix
    config = tomllib.loads((c.runs_dir / "trk" / "config.toml").read_text())["experiment"]
    assert config["backend"] == "truck-sim" and config["learner"]["model"]["n_commands"] == 4


def test_a_truck_whose_controller_is_missing_says_so_and_exits(tmp_path):
    np.save(tmp_path / "frames.npy", np.zeros((2, 48, 64, 3), dtype=np.uint8))
    settings = tmp_path / "truck.toml"
    settings.write_text(TRUCK_TOML.format(watchdog=WATCHDOG_S, port=str(tmp_path / "no-such-tty"), centre=CENTRE, cruise=CRUISE, brake=BRAKE))
    with Cluster(tmp_path, "hw-missing") as c:
        c.start("learner", "learner", *truck_learner_args("truck", 1, 0.1, 0.1))
        c.start("truck", "actor", "--id", "truck-0", "--backend", "truck", "--settings", str(settings))
        assert c.wait("truck", 60) == 1
        assert re.search(r"cannot drive truck: .*no-such-tty", c.log("truck")), c.log("truck")[-2000:]
        assert "Traceback" not in c.log("truck")


def test_refused_weights_brake_the_truck_briefly_and_lfi_estop_stops_it_for_good(tmp_path):
    import subprocess

    from cluster_helpers import LFI

    controller = PtyController()
    try:
        np.save(tmp_path / "frames.npy", np.zeros((2, 48, 64, 3), dtype=np.uint8))
        settings = tmp_path / "truck.toml"
        settings.write_text(TRUCK_TOML.format(watchdog=WATCHDOG_S, port=controller.port, centre=CENTRE, cruise=CRUISE, brake=BRAKE))
        with Cluster(tmp_path, "hw-estop") as c:
            c.start("learner", "learner", *truck_learner_args("truck", 2, 0.15, 0.1))
            c.start("overseer", "overseer", "--profile", "truck")
            c.start("truck", "actor", "--id", "truck-0", "--backend", "truck", "--settings", str(settings))
            # Weights that fail validation while the policy drives: the watchdog brakes
            # (until the next verdict) and the truck drives on with the version it has.
            c.wait_for_log("truck", r"iteration 1: drive for", 90)
            time.sleep(1.0)
            with open_session(c.router.client_options("learner")) as s:
                put_at = time.monotonic()
                put_reliable(s, keys.learner_weights("hw-estop"), b"\x93garbage")
            c.wait_for_log("truck", r"watchdog tripped: weights refused", 10)

            # The controller's reader thread may not have read the brake yet when the log line is seen: wait for it,
            # then hold it to arriving within 0.5 s of the put.
            def braked() -> list[float]:
                return [at for at, steer, t in controller.throttle_after(put_at) if (steer, t) == (CENTRE, BRAKE)]

            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline and not braked():
                time.sleep(0.01)
            assert braked() and braked()[0] < put_at + 0.5, (braked()[:1], put_at)
            assert "refused weights" in c.log("truck") and "driving on with version 1" in c.log("truck")
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and sum(t == CRUISE for _, _, t in controller.throttle_after(put_at + 0.5)) < 5:
                time.sleep(0.05)
            assert sum(t == CRUISE for _, _, t in controller.throttle_after(put_at + 0.5)) >= 5, c.log("truck")[-2000:]
            sent = subprocess.run(
                [*LFI, "estop", "truck-0", "--run", "hw-estop", "--reason", "test", "--connect", c.endpoint, *c.common("estop")[4:]],
                capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            done_at = time.monotonic()
            assert sent.returncode == 0 and "e-stop acknowledged by truck-0" in sent.stdout, sent.stderr
            assert c.wait("truck", 30) == 0
            # the overseer still answers, so only the e-stop can have braked it, and it brakes
            # before the command has even finished (the put is sent before the session closes)
            lines = controller.throttle_after(0)
            last_cruise = max(at for at, _, t in lines if t == CRUISE)
            after = [(at, steer, t) for at, steer, t in lines if at > last_cruise]
            assert after and all((steer, t) == (CENTRE, BRAKE) for _, steer, t in after), after
            assert after[0][0] <= done_at + 0.05, after[0][0] - done_at
            log = c.log("truck")
            assert "E-STOP latched: test" in log and "E-STOP (test)" in log
    finally:
        controller.close()
