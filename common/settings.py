"""Settings declared once: a dataclass field, its docstring and its default are the
command-line option, its `--help` line, the config file's key and what a run writes back.

Every command's settings are a tree of dataclasses (`ExperimentSettings` holding a
`LearnerSettings`, ...). `leaves(cls)` walks the tree: each leaf field is one setting,
named on the command line after the field (`train_steps` → `--train-steps`) unless its
metadata names another (`field(default=0.5, metadata=flag("delay"))`), documented by the
string under it, defaulting to what the root's default instance holds. `build` starts
from those defaults, applies a TOML file, then the options given on the command line,
and converts the result with msgspec, which checks every type (an enum choice, an int)
and names the key it rejects. `dump` writes a resolved tree back as TOML, which `build`
reads to rerun a run exactly. `leaf_named` finds a setting by either of its names, as
a sweep's grid gives them (``seed``, ``lr``, ``learner.lr``); `build` converts text
values too (``"1e-4"``, ``"true"``, an enum's value) by the same rules::

    settings = build(ExperimentSettings, config=Path("runs/r1/config.toml"), given={("seed",): 3})
    dump(settings, run_dir / "config.toml")
    build(ExperimentSettings, given={leaf_named(ExperimentSettings, "lr").path: "1e-4"})

A nested tree that several commands share (a world, an overseer) need not put all of
its settings on each command line: `metadata=only("scenario", "traffic")` on the field
that holds it makes just those options, and the rest are set in the file;
`metadata=without("min_actors")` makes all but those (what the holder derives). A root
whose defaults follow from one of its own settings (the overseer's from its profile)
defines `rebase(self)`, the defaults for the choices made in `self`: `build` resolves
once, then again over those defaults, so a file or flag still overrides what the
profile says.

`common/options.py` turns the same leaves into typer options.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import enum
import functools
import inspect
import textwrap
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import tomli_w

CONFIG_NAME = "config.toml"
"""What every run writes into its folder: the settings it ran with."""


class SettingsError(ValueError):
    """A settings file or value that cannot be used; the message names the file and key."""


def flag(name: str) -> dict[str, str]:
    """Field metadata: expose this setting as `--<name>` instead of its field name."""
    return {"flag": name}


HIDDEN = {"cli": False}
"""Field metadata: a setting (or a nested tree) of the config file only, not an option."""


def only(*paths: str, renamed: dict[str, str] | None = None) -> dict[str, Any]:
    """Field metadata of a nested tree: only these of its settings are options.

    `paths` are dotted below the field (``"delay.jitter"``); `renamed` maps more of them
    to their option names (``{"delay.seconds": "delay"}``). The others stay settings of
    the config file. Combine with `panel` by ``|``.
    """
    return {"only": {**dict.fromkeys(paths), **(renamed or {})}}


def without(*paths: str) -> dict[str, Any]:
    """Field metadata of a nested tree: all of its options but these (dotted paths below
    the field, each a setting or a tree of them), which the parent sets (a launcher that
    derives them); they stay settings of the config file.
    """
    return {"without": paths}


RUN, WORLD, LEARNING, BUS, ADVANCED = "Run", "World", "Learning", "Bus", "Advanced"
"""The `--help` panels a command's options are grouped in (`panel(...)`)."""

PANELS = (RUN, WORLD, LEARNING, BUS)
"""The panels `--help` lists first, in this order; any other follows, and ADVANCED, briefly, last (`common/help.py`)."""


def panel(title: str) -> dict[str, str]:
    """Field metadata: `--help` lists this setting's option, or those of the tree below it, under `title`."""
    return {"panel": title}


@dataclass(frozen=True)
class Leaf:
    """One setting: where it lives in the tree, its option name, type, default and help."""

    path: tuple[str, ...]
    flag: str
    type: Any
    default: Any
    doc: str
    panel: str | None = None
    """The `--help` panel its option is listed under (None: the usual one)."""

    @property
    def key(self) -> str:
        """The dotted config-file key, e.g. learner.train_steps."""
        return ".".join(self.path)

    @property
    def param(self) -> str:
        """A Python identifier unique in the tree (the typer parameter's name)."""
        return "__".join(self.path)


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass (and its dataclass bases), read from its source."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body  # type: ignore[attr-defined]
        except (OSError, TypeError):
            continue
        for node, after in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[node.target.id] = inspect.cleandoc(after.value.value)
    return docs


def _is_settings(hint: Any) -> bool:
    return isinstance(hint, type) and dataclasses.is_dataclass(hint)


def leaves(cls: type, root: Any = None, prefix: tuple[str, ...] = (), in_panel: str | None = None, strict: bool = True, everything: bool = False) -> list[Leaf]:
    """Every setting of the tree under `cls` that is an option, defaults taken from `root` (default: `cls()`).

    Raises TypeError for a tree that cannot be a command line: an undocumented setting,
    two settings with the same option name (give one `metadata=flag(...)`), or an
    `only(...)` that names no setting. With `strict` off such a tree is walked as it is
    (an undocumented setting's doc is empty); with `everything`, every setting but the
    HIDDEN ones, whatever `only` and `without` leave to the config file.
    """
    root = cls() if root is None else root
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    found: list[Leaf] = []
    for f in dataclasses.fields(cls):
        if not f.init or not f.metadata.get("cli", True):
            continue
        value, here = getattr(root, f.name), f.metadata.get("panel", in_panel)
        if _is_settings(hints[f.name]):
            below = leaves(hints[f.name], value, prefix + (f.name,), here, strict, everything)
            if "only" in f.metadata and not everything:
                below = _select(below, len(prefix) + 1, f.metadata["only"], f"{cls.__name__}.{f.name}")
            if "without" in f.metadata and not everything:
                below = _drop(below, len(prefix) + 1, f.metadata["without"], f"{cls.__name__}.{f.name}")
            found += below
            continue
        if f.name not in docs and strict:
            raise TypeError(f"setting {cls.__name__}.{f.name} has no docstring (the string under the field is its --help)")
        found.append(Leaf(prefix + (f.name,), f.metadata.get("flag", f.name.replace("_", "-")), hints[f.name], value, docs.get(f.name, ""), here))
    if not prefix and strict:
        _check_unique(found)
    return found


def _select(below: list[Leaf], depth: int, chosen: dict[str, str | None], where: str) -> list[Leaf]:
    """The leaves of a nested tree that `only(...)` names, renamed as it says."""
    names = {".".join(leaf.path[depth:]) for leaf in below}
    if unknown := set(chosen) - names:
        raise TypeError(f"{where}: only() names {sorted(unknown)}, not settings of it; it has {sorted(names)}")
    picked = [leaf for leaf in below if ".".join(leaf.path[depth:]) in chosen]
    return [dataclasses.replace(leaf, flag=chosen[".".join(leaf.path[depth:])] or leaf.flag) for leaf in picked]


def _drop(below: list[Leaf], depth: int, dropped: tuple[str, ...], where: str) -> list[Leaf]:
    """The leaves of a nested tree but those `without(...)` names (a name may be a tree: all below it go)."""

    def named(leaf: Leaf, path: str) -> bool:
        return leaf.path[depth:][: len(path.split("."))] == tuple(path.split("."))

    if unknown := [path for path in dropped if not any(named(leaf, path) for leaf in below)]:
        raise TypeError(f"{where}: without() names {sorted(unknown)}, not options of it")
    return [leaf for leaf in below if not any(named(leaf, path) for path in dropped)]


def leaf_named(cls: type, name: str) -> Leaf:
    """The setting of `cls`'s tree that `name` names: its dotted key (``learner.lr``, or
    ``seed`` at the top), else its option name (``lr``; dashes or underscores alike,
    a leading ``--`` allowed). SettingsError for a name that names none, or several.
    A key finds any setting but a HIDDEN one, an option name only an option."""
    found = leaves(cls, strict=False)
    by_key = {leaf.key: leaf for leaf in leaves(cls, strict=False, everything=True)} | {leaf.key: leaf for leaf in found}
    if name in by_key:
        return by_key[name]
    option = name.removeprefix("--").replace("_", "-")
    named = [leaf for leaf in found if leaf.flag == option]
    if len(named) == 1:
        return named[0]
    if named:
        raise SettingsError(f"{name!r} is the option name of {', '.join(leaf.key for leaf in named)}: give the dotted key of one")
    part = option.replace("-", "_")
    close = difflib.get_close_matches(option, [leaf.flag for leaf in found] + list(by_key), n=3)
    close += [leaf.key for leaf in by_key.values() if part in leaf.path and leaf.key not in close]  # delay -> overseer.delay.seconds
    raise SettingsError(f"no setting {name!r}" + (f"; did you mean {' or '.join(close)}?" if close else f"; the settings are {', '.join(by_key)}"))


def _check_unique(found: list[Leaf]) -> None:
    seen: dict[str, Leaf] = {}
    for leaf in found:
        if leaf.flag in seen:
            raise TypeError(f"--{leaf.flag} names both {seen[leaf.flag].key} and {leaf.key}; give one of them metadata=flag(...)")
        seen[leaf.flag] = leaf


def to_tree(settings: Any) -> dict[str, Any]:
    """The settings as nested plain dicts (enums as their values), as a config file holds them."""
    return msgspec.to_builtins(settings)


def load_toml(path: Path) -> dict[str, Any]:
    """A TOML settings file, or SettingsError saying why it cannot be read."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise SettingsError(f"{path}: no such settings file") from None
    except tomllib.TOMLDecodeError as e:
        raise SettingsError(f"{path}: not valid TOML: {e}") from None


def _merge(tree: dict[str, Any], update: dict[str, Any], where: str, prefix: str = "") -> None:
    for name, value in update.items():
        key = f"{prefix}{name}"
        if name not in tree:
            raise SettingsError(f"{where}: unknown setting {key!r}; known here: {', '.join(sorted(tree))}")
        if isinstance(tree[name], dict):
            if not isinstance(value, dict):
                raise SettingsError(f"{where}: {key!r} is a table of settings, got {value!r}")
            _merge(tree[name], value, where, key + ".")
        else:
            tree[name] = value


def _set(tree: dict[str, Any], path: tuple[str, ...], value: Any) -> None:
    for part in path[:-1]:
        tree = tree[part]
    tree[path[-1]] = value.value if isinstance(value, enum.Enum) else value


def build(cls: type, config: Path | None = None, given: dict[tuple[str, ...], Any] | None = None, base: Any = None) -> Any:
    """Defaults (`base`'s values, default `cls()`), then the TOML file `config`, then `given`
    (path → value), checked and converted; a value may be the text of one (``"3"``, ``"true"``).

    Where no `base` is given and `cls` has `rebase`, the defaults are those of `rebase()`
    on the settings so made (the file and `given` are applied again over them).
    """
    file = load_toml(config) if config is not None else {}
    where = str(config) if config is not None else "settings"
    settings = _resolve(cls() if base is None else base, file, where, given or {})
    if base is None and hasattr(settings, "rebase"):
        settings = _resolve(settings.rebase(), file, where, given or {})
    return settings


def _resolve(base: Any, file: dict[str, Any], where: str, given: dict[tuple[str, ...], Any]) -> Any:
    tree = to_tree(base)
    _merge(tree, file, where)
    for path, value in given.items():
        _set(tree, path, value)
        where = "options"
    try:
        return msgspec.convert(tree, type(base), strict=False)
    except msgspec.ValidationError as e:
        raise SettingsError(f"{where}: {e}") from None
    except (ValueError, TypeError) as e:  # a settings class's own __post_init__ check
        raise SettingsError(f"{where}: {e}") from None


def chosen(config: Path | None, given: dict[tuple[str, ...], Any]) -> frozenset[str]:
    """The dotted keys that the file `config` or the options `given` set (for checks of what goes with what)."""
    keys = {".".join(path) for path in given}

    def walk(tree: dict[str, Any], prefix: str) -> None:
        for name, value in tree.items():
            if isinstance(value, dict):
                walk(value, f"{prefix}{name}.")
            else:
                keys.add(prefix + name)

    if config is not None:
        walk(load_toml(config), "")
    return frozenset(keys)


def _without_none(tree: dict[str, Any]) -> dict[str, Any]:
    # TOML has no null: an unset optional setting is left out and reads back as its default.
    return {k: _without_none(v) if isinstance(v, dict) else v for k, v in tree.items() if v is not None}


def dump(settings: Any, path: Path) -> None:
    """Write the settings as a TOML file that `build(type(settings), config=path)` reads back equal.

    A setting whose value is None is left out, so it must default to None (checked).
    """
    tree = to_tree(settings)
    _check_nones(type(settings), tree)
    text = f"# The settings of this run; rerun it with --config {path.name}\n" + tomli_w.dumps(_without_none(tree))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _check_nones(cls: type, tree: dict[str, Any]) -> None:
    defaults = to_tree(cls())

    def walk(got: dict[str, Any], default: dict[str, Any], prefix: str) -> None:
        for name, value in got.items():
            if isinstance(value, dict):
                walk(value, default[name], f"{prefix}{name}.")
            elif value is None and default[name] is not None:
                raise SettingsError(f"{prefix}{name} is None but defaults to {default[name]!r}: a TOML file cannot say so")

    walk(tree, defaults, "")


def optional_inner(hint: Any) -> Any:
    """`X | None` → X; anything else unchanged."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint
