"""`--help` fits an 80-column terminal (common/help.py): for every `lfi` command, every line
is at most 80 characters and every option's name is there whole (a name that is cut
cannot be typed); the options come in the panels' order (run, world, learning, bus,
then the rest, advanced last), and `lfi up --help` is at most two screens."""

from __future__ import annotations

import re

import pytest
import typer
from typer.testing import CliRunner

from common.help import ALL_FLAG
from services.cli import app

SCREEN = 64
"""Lines of one screen of a terminal (a laptop's full-height one)."""


def commands(group=None, prefix=()) -> list[tuple[str, ...]]:
    group = group or typer.main.get_command(app)
    found: list[tuple[str, ...]] = []
    for name, command in group.commands.items():
        found += commands(command, (*prefix, name)) if hasattr(command, "commands") else [(*prefix, name)]
    return found


def at_80(*args: str) -> str:
    result = CliRunner().invoke(app, list(args), env={"COLUMNS": "80"}, terminal_width=80)
    assert result.exit_code == 0, result.output
    return result.output


def option_names(path: tuple[str, ...]) -> list[str]:
    command = typer.main.get_command(app)
    for name in path:
        command = command.commands[name]
    return [n for p in command.params for n in (*p.opts, *p.secondary_opts) if n.startswith("--")]


def test_every_command_is_listed():
    assert len(commands()) >= 18 and ("up",) in commands() and ("dataset", "check") in commands()


@pytest.mark.parametrize("path", commands(), ids=" ".join)
@pytest.mark.parametrize("which", ["--help", ALL_FLAG])
def test_help_fits_80_columns_with_every_name_whole(path, which):
    text = at_80(*path, which)
    wide = [line for line in text.splitlines() if len(line) > 80]
    assert not wide, wide
    assert "…" not in text
    words = set(re.findall(r"--[\w-]+", text))
    missing = [name for name in option_names(path) if name not in words]
    assert not missing, f"lfi {' '.join(path)} {which} lacks {missing}"


def test_up_help_is_two_screens_with_the_panels_in_order():
    text = at_80("up", "--help")
    lines = text.splitlines()
    assert len(lines) <= 2 * SCREEN, len(lines)
    heads = [line.rstrip(":") for line in lines if re.match(r"^[A-Z]\w*[^:]*:$", line)]
    assert heads[:4] == ["Run", "World", "Learning", "Bus"], heads
    assert heads[-1].startswith("Advanced"), heads
    assert len(at_80("up", ALL_FLAG).splitlines()) > len(lines)  # the advanced ones described there


def test_an_advanced_option_is_one_line_in_help_and_described_in_help_all():
    brief, full = at_80("up", "--help"), at_80("up", ALL_FLAG)
    assert "--restart-window <float> [300.0]" in brief and "crash loop" not in brief
    assert "crash loop" in " ".join(full.split())
