"""The class of every labelled step, and the weight a class gets in training.

Methods that came after the paper weight samples by where they came from: IWR
(Mandlekar et al., RSS 2020) samples interventions as often as everything else;
Sirius (Liu et al., RSS 2023) also down-weights the robot's own steps just before an
intervention. Every stored segment already says where its steps came from (``mode``,
``driver``, ``labelled``, ``backtracked``), so the classes are derived from those fields
and need nothing new on the wire or in the store; the learner's sampler and the LeRobot
export both call `classify_episode`, so the two always agree::

    classes = classify_episode(segments_of_one_episode)       # one int8 array per segment
    weights = class_weights(WEIGHTINGS["sirius"], counts)      # float per class, mean 1

The classes, for a labelled step (an unlabelled one is `UNLABELLED`):

- ``demonstration``: the expert drove, in an episode of a ``demo`` or ``lfd`` drive
  that the expert drove throughout (iteration 0's demonstrations; the ``lfd`` mode's).
- ``intervention``: the expert drove, taking over from the policy.
- ``pre_intervention``: the policy drove and is labelled with its own action, within
  `PRE_INTERVENTION_STEPS` before a takeover of the same episode (``demo`` mode keeps
  these; Sirius' class: the actions that led to the takeover).
- ``backtracked``: the policy drove, relabelled by Backtrack(a*_t, a_{t-M}, j) (``lbb``).
- ``post_intervention``: the policy drove after a takeover and ``lbb`` kept it (M′).
- ``policy``: any other policy step that is labelled: ``demo`` mode's own actions,
  ``dagger``'s steps labelled with the expert's opinion.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from common.driving import DRIVER_EXPERT, DRIVER_POLICY
from common.segment import Segment
from services.learner.weighting import CLASS_NAMES, N_CLASSES, NATURAL, REST, WEIGHTINGS, SampleClass, Weighting

UNLABELLED = -1
"""The class value of a step that is context only (look-ahead, the gap between two takeovers)."""

PRE_INTERVENTION_STEPS = 4
"""Policy steps before a takeover that are ``pre_intervention``: Sirius marks 15 steps at
robomimic's 20 Hz (0.75 s, `fixed_preintv_length`); 0.75 s is 4 steps at this project's 5 Hz."""

DEMONSTRATION_MODES = ("demo", "lfd")


def classify_episode(segments: Sequence[Segment], pre_intervention_steps: int = PRE_INTERVENTION_STEPS) -> list[np.ndarray]:
    """The class of each step of each of one episode's segments (int8, `UNLABELLED` where not labelled).

    The segments may come in any order and may leave gaps (``col`` keeps only the
    expert's steps); a takeover is an expert step whose episode step before it was
    driven by the policy, or is not in any segment."""
    if not segments:
        return []
    driver: dict[int, int] = {}
    for seg in segments:
        driver.update(zip(seg.steps.tolist(), seg.driver.tolist()))
    demonstration = all(seg.mode in DEMONSTRATION_MODES for seg in segments) and DRIVER_POLICY not in driver.values()
    takeovers = sorted(s for s, d in driver.items() if d == DRIVER_EXPERT and driver.get(s - 1, DRIVER_POLICY) == DRIVER_POLICY)
    return [_classify(seg, demonstration, np.asarray(takeovers, dtype=np.int64), pre_intervention_steps) for seg in segments]


def _classify(seg: Segment, demonstration: bool, takeovers: np.ndarray, window: int) -> np.ndarray:
    out = np.full(len(seg), UNLABELLED, dtype=np.int8)
    expert = seg.driver == DRIVER_EXPERT
    out[expert] = SampleClass.DEMONSTRATION if demonstration else SampleClass.INTERVENTION
    policy = ~expert
    out[policy] = SampleClass.POLICY
    if seg.mode == "lbb":
        out[policy] = SampleClass.POST_INTERVENTION
    elif seg.mode == "demo" and takeovers.size and window > 0:
        # Steps to the next takeover at or after each step (a policy step is never one itself).
        nxt = np.searchsorted(takeovers, seg.steps, side="left")
        ahead = np.where(nxt < takeovers.size, takeovers[np.minimum(nxt, takeovers.size - 1)] - seg.steps, np.iinfo(np.int64).max)
        out[policy & (ahead <= window)] = SampleClass.PRE_INTERVENTION
    out[seg.backtracked] = SampleClass.BACKTRACKED
    out[~seg.labelled] = UNLABELLED
    return out


def expert_labels(seg: Segment) -> int:
    """How many of the segment's labels took the expert: the steps it drove (demonstrations, interventions), and
    in ``dagger`` the policy's steps it labelled with its opinion. Backtracked and post-intervention labels are
    derived from the expert's takeover or the policy's own action, so they cost the expert nothing more."""
    asked = (seg.driver == DRIVER_EXPERT) | (seg.mode == "dagger")
    return int((seg.labelled & asked).sum())


def classify_all(segments: Sequence[Segment], pre_intervention_steps: int = PRE_INTERVENTION_STEPS) -> list[np.ndarray]:
    """`classify_episode` over a data set's segments, grouped by (actor, episode); in the order given."""
    groups: dict[tuple[str, int], list[int]] = {}
    for i, seg in enumerate(segments):
        groups.setdefault((seg.actor_id, seg.episode), []).append(i)
    out: list[np.ndarray] = [np.empty(0, np.int8)] * len(segments)
    for members in groups.values():
        for i, classes in zip(members, classify_episode([segments[i] for i in members], pre_intervention_steps)):
            out[i] = classes
    return out


# -- weights (what the presets of services/learner/weighting.py give a data set) ------------


def class_weights(weighting: Weighting, counts: Sequence[int] | np.ndarray) -> np.ndarray:
    """The weight of one sample of each class, given how many samples each class has.

    Scaled so that the mean weight over the samples is 1 (the unweighted loss's scale),
    and 0 for a class with no samples. A share (Sirius' and IWR's form) is the fraction of
    the total weight its class gets, so its weight is share / (count / N); `NATURAL` is
    weight 1 before scaling (the class keeps its share); `REST` classes split what is left
    in proportion to their counts. Shares of classes that have no samples are dropped, and
    where the fixed and natural shares leave nothing (Sirius' demonstrations above 49.8 %
    of the data, which its formula would give a negative weight) the `REST` classes get 0;
    the weights are then rescaled, so they always sum to N."""
    counts = np.asarray(counts, dtype=np.float64)
    if counts.shape != (N_CLASSES,) or np.any(counts < 0):
        raise ValueError(f"counts must be {N_CLASSES} numbers >= 0, got {counts!r}")
    n = counts.sum()
    w = np.zeros(N_CLASSES)
    if n == 0:
        return w
    present = counts > 0
    if weighting.fixed:
        w[present] = np.asarray(weighting.shares, dtype=np.float64)[present]
    else:
        share = np.zeros(N_CLASSES)
        for c, s in enumerate(weighting.shares):
            if present[c]:
                share[c] = counts[c] / n if s == NATURAL else (0.0 if s == REST else float(s))
        rest = [c for c, s in enumerate(weighting.shares) if s == REST and present[c]]
        left = 1.0 - share.sum()
        if rest and left > 0:
            share[rest] = left * counts[rest] / counts[rest].sum()
        w[present] = share[present] / (counts[present] / n)
    total = (w * counts).sum()
    if total <= 0:
        raise ValueError(f"sample weights {weighting.name!r} give every sample present a weight of 0 (counts {counts.astype(int).tolist()})")
    return w * (n / total)


def describe(weighting: Weighting, counts: Sequence[int] | np.ndarray) -> str:
    """One line: each present class's count, weight and share of the total weight."""
    counts = np.asarray(counts)
    w = class_weights(weighting, counts)
    total = (w * counts).sum()
    parts = [f"{CLASS_NAMES[c]} {int(counts[c])} × {w[c]:.3g} ({w[c] * counts[c] / total:.1%})" for c in range(N_CLASSES) if counts[c]]
    return f"sample weights {weighting.name}: " + ", ".join(parts)


def counts_of(classes: np.ndarray) -> np.ndarray:
    """How many steps of each class `classes` holds (`UNLABELLED` not counted)."""
    classes = np.asarray(classes)
    return np.bincount(classes[classes >= 0].astype(np.int64), minlength=N_CLASSES)


def weights_table(classes: np.ndarray, presets: Mapping[str, Weighting] = WEIGHTINGS) -> dict[str, dict[str, float]]:
    """Each preset's weight per class for these steps' counts (what the export writes into its metadata)."""
    counts = counts_of(classes)
    return {name: dict(zip(CLASS_NAMES, class_weights(w, counts).round(6).tolist())) for name, w in presets.items()}
