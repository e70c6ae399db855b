"""The import contract and what each entry point loads.

- `lint-imports` keeps pyproject.toml's contracts: the services (actor, learner,
  overseer, monitor, router) import none of each other, the lab and the command line
  sit above them, common below; inside the lab, the proofs above the launcher above the
  experiments; no two sibling modules or packages import each other, even inside a
  function; and the contracts bite (a copy of the tree with one actor → overseer import
  breaks the first two, one with fuzz.py importing fuzz_cli.py again, a circle, the last).
- The learner on the bus loads no simulator, and the real truck's actor (`lfi actor
  --backend truck`, up to its bus connection, then its vehicle driving a dry run)
  loads no simulator and no Rerun: `pip install '.[truck]'` is all a truck needs.

Each check runs in a fresh interpreter, so what this test process imported does not count.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from zenoh_helpers import free_port

ROOT = Path(__file__).resolve().parent.parent
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")
SIMULATORS = ("highway_env", "gymnasium", "pybullet", "pybullet_data", "pygame")
VIEWER = ("rerun",)
CONTRACTS = 5


def lint_imports(cwd: Path) -> subprocess.CompletedProcess:
    assert LINT_IMPORTS.exists(), f"{LINT_IMPORTS} is missing: install the test extra (deploy/setup.sh does)"
    return subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=cwd, capture_output=True, text=True, timeout=120)


def loaded_after(code: str, *args: str) -> dict:
    """Run `code` in a fresh interpreter; its exit code, output and which of the heavy modules it loaded."""
    watch = SIMULATORS + VIEWER + ("torch", "zenoh")
    probe = (
        f"import atexit, json, sys\natexit.register(lambda: print('LOADED ' + json.dumps(sorted(m for m in {watch!r} if m in sys.modules)), file=sys.stderr))\n"
    )
    p = subprocess.run([sys.executable, "-c", probe + code, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)
    line = [x for x in p.stderr.splitlines() if x.startswith("LOADED ")]
    assert line, p.stderr[-3000:]
    return {"rc": p.returncode, "out": p.stdout, "err": p.stderr, "loaded": json.loads(line[-1][len("LOADED ") :])}


def test_the_import_contract_holds():
    p = lint_imports(ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    assert f"Contracts: {CONTRACTS} kept, 0 broken." in p.stdout, p.stdout


def with_import(tmp_path: Path, module: str, line: str) -> Path:
    """A copy of the tree whose `module` (a path under the root) ends with one more import `line`."""
    for part in ("common", "services"):
        shutil.copytree(ROOT / part, tmp_path / part, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    with open(tmp_path / module, "a") as f:
        f.write(line + "  # noqa: E402, F401\n")
    return tmp_path


def test_a_service_importing_another_breaks_the_contract(tmp_path):
    p = lint_imports(with_import(tmp_path, "services/actor/actor.py", "from services.overseer.expert import Expert"))
    assert p.returncode == 1, p.stdout
    assert f"Contracts: {CONTRACTS - 2} kept, 2 broken." in p.stdout, p.stdout  # the peers and the layers
    assert "services.actor.actor -> services.overseer.expert" in p.stdout


def test_an_import_circle_breaks_the_contract(tmp_path):
    # fuzz_cli.py imports fuzz.py inside its command; fuzz.py importing fuzz_cli.py closes a circle.
    p = lint_imports(with_import(tmp_path, "services/lab/proofs/fuzz.py", "from services.lab.proofs.fuzz_cli import fuzz_command"))
    assert p.returncode == 1, p.stdout
    assert f"Contracts: {CONTRACTS - 1} kept, 1 broken." in p.stdout, p.stdout
    assert "No cycles are allowed in services.lab.proofs" in p.stdout, p.stdout


def test_an_experiment_using_the_launcher_breaks_the_lab_layers(tmp_path):
    p = lint_imports(with_import(tmp_path, "services/lab/experiments/experiment.py", "from services.lab.launcher.cluster import Cluster"))
    assert p.returncode == 1, p.stdout
    assert f"Contracts: {CONTRACTS - 2} kept, 2 broken." in p.stdout, p.stdout  # the lab's layers, and a circle (up.py scores on the bank)
    assert "services.lab.experiments.experiment -> services.lab.launcher.cluster" in p.stdout, p.stdout


def test_the_learner_service_loads_no_simulator():
    r = loaded_after("import services.learner.service, services.learner.cli")
    assert r["rc"] == 0, r["err"][-3000:]
    assert r["loaded"] == ["torch", "zenoh"]


TRUCK_TOML = """\
control_hz = 5.0
[serial]
port = "loop://"
protocol = "arduino"
[[cameras]]
kind = "replay"
path = "frames.npy"
"""

TRUCK_ACTOR = """
import runpy
sys.argv = ["lfi", "actor", "--backend", "truck", "--settings", sys.argv[1], "--connect", sys.argv[2]]
runpy.run_module("services.cli", run_name="__main__")
"""

TRUCK_DRY_RUN = """
from common.driving import validate_action
from common.models import ModelSettings
from services.actor.backends import BackendSettings, backend_info, make_vehicle
from services.actor.policies import LearnedPolicy

settings = BackendSettings(backend="truck", truck_settings=sys.argv[1], realtime=True)
info = backend_info(settings)
policy = LearnedPolicy(ModelSettings(policy="subgoal", n_commands=len(info.commands), frame_stack=info.frame_stack, frame_size=info.frame_size))
with make_vehicle(settings, seed=0) as truck:
    ob = truck.start_episode()
    truck.watchdog.feed()
    action = validate_action(policy.act(ob.policy_input()))
    applied = truck.send_action(action)
    print(json.dumps({"frames": list(ob.frames.shape), "action": action.tolist(), "applied": applied.tolist(), "step": truck.get_observation().features.step}))
"""


def truck_settings(tmp_path) -> Path:
    np.save(tmp_path / "frames.npy", np.random.default_rng(0).integers(0, 256, (3, 48, 64, 3), dtype=np.uint8))
    path = tmp_path / "truck.toml"
    path.write_text(TRUCK_TOML)
    return path


def test_the_truck_actor_loads_no_simulator_and_no_viewer(tmp_path):
    settings = truck_settings(tmp_path)
    # The real command line, as far as it goes without a router: it has read the truck's
    # settings and loaded the actor service when the bus refuses it.
    r = loaded_after(TRUCK_ACTOR, str(settings), f"tcp/127.0.0.1:{free_port()}")
    assert r["rc"] == 1 and "cannot reach a Zenoh router" in r["err"], r["err"][-3000:]
    assert r["loaded"] == ["torch", "zenoh"]
    # Then the vehicle the actor would open, driven one step by the policy (loop:// port, replayed frames).
    r = loaded_after(TRUCK_DRY_RUN, str(settings))
    assert r["rc"] == 0, r["err"][-3000:]
    drove = json.loads(r["out"].splitlines()[-1])
    assert drove["frames"] == [4, 84, 84] and drove["step"] == 1 and drove["applied"] == drove["action"]
    assert not set(r["loaded"]) & set(SIMULATORS + VIEWER), r["loaded"]
