"""`--help` that fits a terminal: every option's name whole, the options a user needs first.

`HelpCommand` is the click command class of every `lfi` command (`services/cli.py`). Its
`--help` is plain text at the terminal's width (80 columns at most, click's own layout:
the name, its type, then the help wrapped beside it or, for a long name, below it), so no
option name is ever cut. The options come in panels (`common/settings.py::panel`), in
the order of `PANELS` (run, world, learning, bus, then any other), each option's default
after its help; the `ADVANCED` panel comes last and, unless `--help-all` is given, one
line per option (its name, type and default) side by side; `--help-all` describes every
option::

    app.command("up", cls=HelpCommand)(up)
"""

from __future__ import annotations

import re
import textwrap
from typing import Any

import typer.core
from typer._click.core import Context, Parameter  # typer 0.29 carries its own click: its commands are of that one
from typer._click.utils import echo
from typer._coercion import bool_flag_type_descriptor
from typer.core import TyperArgument, TyperOption

from common.settings import ADVANCED, PANELS

ALL_FLAG = "--help-all"
"""The option that prints every option's help, the advanced ones too."""

DEFAULT_PANEL = "Options"
"""The panel of an option that names none."""


def _show_all(ctx: Context, _param: Parameter, value: bool) -> None:
    if value and not ctx.resilient_parsing:
        ctx.meta["help_all"] = True
        echo(ctx.get_help(), color=ctx.color)
        ctx.exit()


def _panel(param: Parameter) -> str:
    return getattr(param, "rich_help_panel", None) or DEFAULT_PANEL


def _ordered(panels: dict[str, list[TyperOption]]) -> list[str]:
    first = [p for p in PANELS if p in panels]
    rest = [p for p in panels if p not in PANELS and p != ADVANCED]
    return first + rest + ([ADVANCED] if ADVANCED in panels else [])


def _brief(param: TyperOption, ctx: Context) -> str:
    """One line for an advanced option: its names and type, its default."""
    record = param.get_help_record(ctx)
    assert record is not None
    shown = param.show_default if isinstance(param.show_default, str) else None  # settings_command's options say it as text
    return record[0] + (f" [{shown}]" if shown else "")


def _packed(items: list[str], width: int, gap: str = "   ") -> list[str]:
    """The items side by side in lines of at most `width` characters, none split (a longer one alone on its line)."""
    lines: list[str] = []
    for item in items:
        if lines and len(lines[-1]) + len(gap) + len(item) <= width:
            lines[-1] += gap + item
        else:
            lines.append(item)
    return lines


def _write_dl(formatter: Any, rows: list[tuple[str, str]], col_max: int = 28, gap: int = 2) -> None:
    """Click's definition list, but no word split: not at a hyphen (`<runs-dir>`, `--m-post`), nor a long one."""
    first_col = min(max((len(a) for a, _ in rows), default=0), col_max) + gap
    indent = formatter.current_indent
    width = max(formatter.width - first_col - indent, 20)
    for name, text in rows:
        lines = textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False, break_long_words=False) or [""]
        if len(name) > first_col - gap:
            formatter.write(f"{'':>{indent}}{name}\n")
            formatter.write(f"{'':>{indent + first_col}}{lines[0]}\n")
        else:
            formatter.write(f"{'':>{indent}}{name:<{first_col}}{lines[0]}".rstrip() + "\n")
        for line in lines[1:]:
            formatter.write(f"{'':>{indent + first_col}}{line}\n")


def _plain_default(text: str) -> str:
    """`[default: 2]`, not typer's `[default: (2)]` for a default given as text."""
    return re.sub(r"\[default: \((.*)\)\]$", r"[default: \1]", text)


class HelpCommand(typer.core.TyperCommand):
    """A typer command whose `--help` is `common/help.py`'s: plain, whole names, panels in order."""

    def get_params(self, ctx: Context) -> list[Parameter]:
        params = super().get_params(ctx)
        if getattr(self, "_help_all", None) is None:  # one object: click orders eager callbacks by identity
            self._help_all = TyperOption(
                param_decls=[ALL_FLAG],
                type_descriptor=bool_flag_type_descriptor(),
                is_flag=True,
                expose_value=False,
                is_eager=True,
                callback=_show_all,
                help="Show every option's help, the advanced ones too, and exit.",
            )
        return [*params[:-1], self._help_all, params[-1]]  # before --help, which click appends last

    def format_help(self, ctx: Context, formatter: Any) -> None:
        self.format_usage(ctx, formatter)
        self.format_help_text(ctx, formatter)
        self.format_options(ctx, formatter)
        self.format_epilog(ctx, formatter)

    def format_options(self, ctx: Context, formatter: Any) -> None:
        arguments = [p for p in self.get_params(ctx) if isinstance(p, TyperArgument)]
        if arguments:
            with formatter.section("Arguments"):
                _write_dl(formatter, [(r[0], _plain_default(r[1])) for a in arguments if (r := a.get_help_record(ctx))])
        panels: dict[str, list[TyperOption]] = {}
        for p in self.get_params(ctx):
            if isinstance(p, TyperOption) and not p.hidden:
                panels.setdefault(_panel(p), []).append(p)
        everything = ctx.meta.get("help_all", False)
        for name in _ordered(panels):
            if name == ADVANCED and not everything:
                with formatter.section(f"{ADVANCED} ({ALL_FLAG} describes them)"):
                    for line in _packed([_brief(p, ctx) for p in panels[name]], formatter.width - formatter.current_indent):
                        formatter.write(f"{'':>{formatter.current_indent}}{line}\n")
                continue
            records: list[Any] = [(r[0], _plain_default(r[1])) for p in panels[name] if (r := p.get_help_record(ctx))]
            with formatter.section(name):
                _write_dl(formatter, records)
