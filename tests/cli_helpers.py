"""Checks of the command lines made from settings (common/options.py): what `--help`
says of every setting, and what a command hands its service.

Imported as ``cli_helpers`` (tests/ is on sys.path)::

    text = assert_help_documents(["actor", "--help"], ActorServiceSettings)
    got = capture(monkeypatch, services.actor.cli, "drive")
    CliRunner().invoke(app, ["actor", "--seed", "3"]); assert got[0].seed == 3
"""

from __future__ import annotations

import re

from typer.testing import CliRunner

from common.options import _shown
from common.settings import leaves
from services.cli import app


def help_text(args: list[str]) -> str:
    """The help of `lfi <args>` (`--help` read as `--help-all`: every option described,
    the advanced ones too) with whitespace collapsed, so that a wrapped help line reads as one."""
    result = CliRunner().invoke(app, [a if a != "--help" else "--help-all" for a in args], env={"COLUMNS": "240"})
    assert result.exit_code == 0, result.output
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", result.output).split())


def assert_help_documents(args: list[str], root: type) -> str:
    """Every option of `root` is in the help with its docstring and its default; the help text."""
    text = help_text(args)
    for leaf in leaves(root):
        assert f"--{leaf.flag} " in text, leaf.flag
        assert " ".join(leaf.doc.split()) in text, (leaf.flag, leaf.doc)
        shown = _shown(leaf.default)
        if shown:
            doc = " ".join(leaf.doc.split())
            assert re.search(re.escape(doc) + r" \[default: " + re.escape(str(shown)) + r"\]", text), (leaf.flag, shown)
    assert "--config " in text
    return text


def capture(monkeypatch, module, name: str) -> list:
    """Replace `module.name` (the function a command hands its settings to) by one that records what it was given."""
    got: list = []
    monkeypatch.setattr(module, name, lambda *args: got.append(args[0] if len(args) == 1 else args))
    return got


def invoke(args: list[str]):
    """`lfi <args>` in this process."""
    return CliRunner().invoke(app, args, env={"COLUMNS": "240"})
