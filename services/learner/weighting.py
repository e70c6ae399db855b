"""The sample classes by name, and how much each weighs in training: the presets and ``class=weight``.

Plain Python (no numpy), so the settings that name a weighting can check it while the
command line is still only parsing. The weights a preset gives a data set (they depend on
how many samples each class has) are computed in services/learner/sample_classes.py,
which also says which step belongs to which class::

    parse_weighting("sirius")                                  # a preset
    parse_weighting("intervention=2,pre_intervention=0.1")     # fixed relative weights
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


class SampleClass(enum.IntEnum):
    DEMONSTRATION = 0
    INTERVENTION = 1
    PRE_INTERVENTION = 2
    BACKTRACKED = 3
    POST_INTERVENTION = 4
    POLICY = 5


CLASS_NAMES: tuple[str, ...] = tuple(c.name.lower() for c in SampleClass)
N_CLASSES = len(SampleClass)

NATURAL = "natural"
"""A class that keeps its share of the data set (weight 1 before normalising)."""
REST = "rest"
"""Classes that share what the fixed shares and the natural ones leave, in proportion to their counts."""


@dataclass(frozen=True)
class Weighting:
    """How much each class weighs: for each class a share of the total weight (a float), `NATURAL` or `REST`."""

    name: str
    shares: tuple[float | str, ...]
    """One entry per `SampleClass`, in its order."""
    fixed: bool = False
    """True: `shares` are plain relative weights per sample (`parse_weighting`'s ``class=w`` form), not shares."""

    @property
    def uniform(self) -> bool:
        return all(s == NATURAL for s in self.shares) or (self.fixed and len(set(self.shares)) == 1)


def _preset(name: str, **shares: float | str) -> Weighting:
    unknown = set(shares) - set(CLASS_NAMES)
    assert not unknown, f"unknown classes {unknown}"
    return Weighting(name, tuple(shares.get(c, NATURAL) for c in CLASS_NAMES))


WEIGHTINGS: dict[str, Weighting] = {
    "uniform": _preset("uniform"),
    # IWR (Mandlekar et al. 2020; Sirius' baseline `IWRDataset`): interventions drawn as
    # often as all other samples together, each other sample as often as any other.
    "iwr": _preset("iwr", intervention=0.5, **{c: REST for c in CLASS_NAMES if c != "intervention"}),
    # Sirius (Liu et al. 2023, `_sirius_reweight`): demonstrations keep their share,
    # interventions get 50 % of the weight, pre-intervention steps 0.2 %, the robot's
    # other steps the rest. Backtracked and post-intervention steps are the robot's own
    # too (Sirius has no such classes): they share the rest.
    "sirius": _preset("sirius", demonstration=NATURAL, intervention=0.5, pre_intervention=0.002, backtracked=REST, post_intervention=REST, policy=REST),
}
"""The named presets; `parse_weighting` also takes ``class=weight,...``."""


def parse_weighting(spec: str) -> Weighting:
    """A preset's name, or ``class=weight,...`` (relative weights per sample; classes left out weigh 1)."""
    spec = spec.strip()
    if spec in WEIGHTINGS:
        return WEIGHTINGS[spec]
    if "=" not in spec:
        presets, classes = ", ".join(WEIGHTINGS), ", ".join(CLASS_NAMES)
        raise ValueError(f"sample weights {spec!r}: name a preset ({presets}) or give class=weight,... with classes from {classes}")
    weights = dict.fromkeys(CLASS_NAMES, 1.0)
    for part in spec.split(","):
        name, _, value = part.partition("=")
        name = name.strip()
        if name not in weights:
            raise ValueError(f"sample weights {spec!r}: unknown class {name!r}; the classes are {', '.join(CLASS_NAMES)}")
        try:
            w = float(value)
        except ValueError:
            raise ValueError(f"sample weights {spec!r}: {name}'s weight {value!r} is not a number") from None
        if not (w >= 0 and math.isfinite(w)):
            raise ValueError(f"sample weights {spec!r}: {name}'s weight must be a finite number >= 0, got {value!r}")
        weights[name] = w
    if not any(weights.values()):
        raise ValueError(f"sample weights {spec!r}: every class weighs 0, nothing could be drawn")
    return Weighting(spec, tuple(weights[c] for c in CLASS_NAMES), fixed=True)
