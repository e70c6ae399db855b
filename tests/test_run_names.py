"""Run and sweep names that are not names (``..``, ``.``, empty, with a slash) are refused by every command that takes one,
before anything is created: one check (`common.keys.validate_name`), through each command's settings or argument."""

import pytest

from cli_helpers import invoke

BAD = ["..", ".", "", "a/b", "../escape"]

COMMANDS = {
    "experiment": lambda name: ["experiment", "--run", name],
    "learner": lambda name: ["learner", "--run", name],
    "up": lambda name: ["up", "--run", name],
    "actor": lambda name: ["actor", "--run", name],
    "actor id": lambda name: ["actor", "--id", name],
    "estop": lambda name: ["estop", "car-0", "--run", name],
    "overseer": lambda name: ["overseer", "--run", name],
    "monitor": lambda name: ["monitor", "--run", name],
    "export": lambda name: ["export", name],
    "dataset check": lambda name: ["dataset", "check", name],
    "dataset repair": lambda name: ["dataset", "repair", name],
    "sweep": lambda name: ["sweep", name, "--grid", "seed=0,1"],
    "report": lambda name: ["report", name],
}


@pytest.mark.parametrize("name", BAD)
@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_name_that_is_no_name_is_refused_before_anything_is_written(tmp_path, monkeypatch, command, name):
    monkeypatch.chdir(tmp_path)
    result = invoke(COMMANDS[command](name))
    assert result.exit_code == 2, result.output
    assert "error: " in result.output and repr(name[:40]) in result.output, result.output
    assert list(tmp_path.iterdir()) == [] or [p.name for p in tmp_path.iterdir()] == ["runs"] and not any((tmp_path / "runs").rglob("*"))
