"""Experiment settings as a sweep's command line names them, through `common.settings`.

A name is what `common.settings.leaf_named` finds in `ExperimentSettings`' tree: a
dotted key (``learner.lr``, ``overseer.delay.seconds``; a top-level one is plain:
``seed``, ``k``, ``policy``) or an option name of `lfi experiment` (``lr``,
``scenario``, ``bc-steps``; dashes or underscores alike). Values are text, converted
and checked by `common.settings.build` exactly as a config file's or a flag's are. The
backend goes first, with the overseer profile that suits its scale, so every other
setting lands on top of it. A cell's name is made of labels, one per axis::

    key("scenario")                                      # -> "world.scenario"
    settings = experiment_settings([("backend", "truck-sim"), ("overseer.delay.seconds", "1.0")])
    label("overseer.delay.seconds", "1.0")              # -> "d1"
"""

from __future__ import annotations

import functools
import re
from collections.abc import Iterable
from enum import Enum
from typing import Any

from common.backends import BackendName, backend_kind
from common.oversight import overseer_profile
from common.settings import SettingsError, build, leaf_named
from services.learner.settings import ExperimentSettings

BARE_LABELS = ("policy", "collect", "world.scenario", "backend", "truck_scenario", "learner.negatives", "learner.sample_weights")
"""Settings whose value alone labels a cell (``subgoal``, ``lbb``)."""
LABEL_PREFIXES = {"seed": "s", "k": "k", "overseer.delay.seconds": "d", "world.policy_hz": "hz", "world.traffic": "t"}
"""Short prefixes of some others (``s0``, ``k5``, ``d0.5``); any other is prefixed by its option name."""
SEED = "seed"
DELAY = "overseer.delay.seconds"
"""The keys the report looks for: the seed (averaged over), the k and the delay sweeps."""


@functools.cache
def key(name: str) -> str:
    """The dotted key of the setting `name` names; SettingsError if it names none (or several)."""
    return leaf_named(ExperimentSettings, name.strip()).key


def _path(k: str) -> tuple[str, ...]:
    return tuple(k.split("."))


def base_settings(backend: str | None) -> ExperimentSettings:
    """The defaults a cell starts from: the backend's, with its overseer profile."""
    if backend is None:
        return ExperimentSettings()
    try:
        profile = overseer_profile(backend_kind(backend).overseer_profile)
    except ValueError as e:
        raise SettingsError(f"backend={backend}: {e}") from None
    return ExperimentSettings(backend=BackendName(backend), overseer=profile)


def experiment_settings(assignments: Iterable[tuple[str, str]]) -> ExperimentSettings:
    """`ExperimentSettings` from (name, text) pairs, the backend and its profile first, later pairs over earlier."""
    pairs = [(key(name), text.strip()) for name, text in assignments]
    backends = [text for k, text in pairs if k == "backend"]
    base = base_settings(backends[-1] if backends else None)
    for k, text in pairs:
        value(k, text)  # one bad value is named on its own
    return build(ExperimentSettings, given={_path(k): text for k, text in pairs}, base=base)


def value(name: str, text: str) -> Any:
    """`text` converted to the type of the setting `name` names, as `build` converts it."""
    k = key(name)
    try:
        settings = build(ExperimentSettings, given={_path(k): text.strip()})
    except SettingsError as e:
        raise SettingsError(f"{name}={text}: {str(e).removeprefix('options: ')}") from None
    return setting_at(settings, k)


def setting_at(settings: Any, k: str) -> Any:
    """The value of the setting with dotted key `k` in a settings tree."""
    for part in _path(k):
        settings = getattr(settings, part)
    return settings


def label(name: str, text: str) -> str:
    """The part of a cell's name that says `name` = `text` (``seed=0`` -> ``s0``)."""
    k = key(name)
    v = value(k, text)
    shown = v.value if isinstance(v, Enum) else format(v, "g") if isinstance(v, float) else str(v)
    shown = re.sub(r"[^A-Za-z0-9.+-]", "_", shown)
    if k in BARE_LABELS:
        return shown
    return f"{LABEL_PREFIXES.get(k, leaf_named(ExperimentSettings, k).flag)}{shown}"
