"""What an experiment writes beside its metrics for `lfi report`: per-step records of
each drive and the loss curve of each training round.

`StepLog` is an actor's `on_step` hook. It keeps, for every step of one drive, the
episode ordinal, the step and its simulated time, who drove, whether a takeover began
there, whether the episode ended in a failure despite the overseer, and the live
sub-goal distance ‖φ̂_k(s_{t−k}) − φ(s_t)‖ the sub-goal policy computed at that step
(NaN for the branched policy and the first k steps of an episode), and what it takes
to tell afterwards why a failure got past the overseer: the overseer's danger flag,
the policy's and the applied steering, and the privileged features the overseer
judged (`FEATURE_FIELDS`: where the car was in its corridor, how it was turning,
what was ahead and alongside). `save` writes
``runs/<run>/steps/iter-<i>.npz``: plain numeric arrays, no pickle, read back with
`load_steps` (``allow_pickle=False``).

`LossLog` is the learner's per-step hook during one training round: the mean of each
loss term over every `every` gradient steps, saved as ``runs/<run>/losses/v<version>.jsonl``
(one line per window). Both files are written whole and atomically, so a resumed run
that repeats an interrupted drive or round overwrites them with the same content::

    steps = StepLog(policy)
    actor = Actor(..., on_step=steps.on_step)
    actor.run(seconds)
    steps.save(run_dir / "steps" / f"iter-{iteration}.npz")
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from common.driving import DRIVER_EXPERT

FAILURES = ("crash", "departure")
STEP_FIELDS = ("episode", "step", "sim_time", "driver", "takeover_start", "failure", "subgoal_distance")
FEATURE_FIELDS = (
    "speed", "command", "lateral_offset", "heading_error", "corridor_lo", "corridor_hi", "curvature", "yaw_rate", "gap", "ttc", "clear_left", "clear_right",
)  # fmt: skip
"""Features of the step as the overseer judged it (before the action), one float column each."""
DIAGNOSTIC_FIELDS = ("danger", "policy_steer", "applied_steer", *FEATURE_FIELDS)
"""Columns a steps file may carry beyond `STEP_FIELDS` (files written before they were added lack them)."""


class StepLog:
    """Per-step record of one drive; see the module docstring."""

    def __init__(self, policy=None):
        self.policy = policy
        """The policy whose `subgoals` (a `SubgoalDistance`) holds this step's distance, if any."""
        self._columns: dict[str, list] = {name: [] for name in (*STEP_FIELDS, *DIAGNOSTIC_FIELDS)}
        self._episode = -1
        self._previous_driver: int | None = None

    def on_step(self, info: dict) -> None:
        step = info["step"]
        if step.step == 0:  # the actor starts every episode at step 0
            self._episode += 1
            self._previous_driver = None
        subgoals = getattr(self.policy, "subgoals", None)
        distance = subgoals.latest if subgoals is not None and subgoals.latest is not None else math.nan
        c = self._columns
        c["episode"].append(self._episode)
        c["step"].append(step.step)
        c["sim_time"].append(step.sim_time)
        c["driver"].append(step.driver)
        # The same rule as the metrics' takeover count: control passes to the expert.
        c["takeover_start"].append(step.driver == DRIVER_EXPERT and self._previous_driver != DRIVER_EXPERT)
        c["failure"].append(info["observation"].end_reason in FAILURES)
        c["subgoal_distance"].append(distance)
        c["danger"].append(bool(info["verdict"].danger))
        c["policy_steer"].append(float(info["policy_action"][0]))
        c["applied_steer"].append(float(np.asarray(info["applied"])[0]))
        for name in FEATURE_FIELDS:
            c[name].append(float(getattr(info["features"], name)))
        self._previous_driver = step.driver

    def arrays(self) -> dict[str, np.ndarray]:
        c = self._columns
        return {
            "episode": np.asarray(c["episode"], dtype=np.int64),
            "step": np.asarray(c["step"], dtype=np.int64),
            "sim_time": np.asarray(c["sim_time"], dtype=np.float64),
            "driver": np.asarray(c["driver"], dtype=np.uint8),
            "takeover_start": np.asarray(c["takeover_start"], dtype=bool),
            "failure": np.asarray(c["failure"], dtype=bool),
            "subgoal_distance": np.asarray(c["subgoal_distance"], dtype=np.float64),
            "danger": np.asarray(c["danger"], dtype=bool),
            **{name: np.asarray(c[name], dtype=np.float64) for name in ("policy_steer", "applied_steer", *FEATURE_FIELDS)},
        }

    def save(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            # numpy's stub reads **arrays as its allow_pickle keyword; they are arrays.
            np.savez(f, **self.arrays())  # type: ignore[arg-type]
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        return path


def load_steps(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A `StepLog` file's arrays (no pickle: object arrays are refused): `STEP_FIELDS`, and
    whichever `DIAGNOSTIC_FIELDS` it has."""
    with np.load(path, allow_pickle=False) as data:
        missing = set(STEP_FIELDS) - set(data.files)
        if missing:
            raise ValueError(f"{path}: not a steps file (missing {sorted(missing)})")
        return {name: data[name] for name in (*STEP_FIELDS, *DIAGNOSTIC_FIELDS) if name in data.files}


class LossLog:
    """Windowed means of the loss terms of one training round; see the module docstring."""

    def __init__(self, every: int):
        if every < 1:
            raise ValueError(f"losses are logged every >= 1 steps, got {every}")
        self.every = every
        self.lines: list[dict] = []
        self._sums: dict[str, float] = {}
        self._n = 0
        self._last_step = 0

    def on_step(self, step: int, terms: dict[str, float]) -> None:
        """Gradient step `step` (1-based within the round) and its loss terms."""
        for name, value in terms.items():
            self._sums[name] = self._sums.get(name, 0.0) + float(value)
        self._n += 1
        self._last_step = step
        if step % self.every == 0:
            self._flush()

    def _flush(self) -> None:
        if self._n:
            self.lines.append({"step": self._last_step, "steps_averaged": self._n, **{k: v / self._n for k, v in self._sums.items()}})
        self._sums, self._n = {}, 0

    def save(self, path: str | os.PathLike) -> Path:
        self._flush()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(json.dumps(line) + "\n" for line in self.lines))
        os.replace(tmp, path)
        return path


def read_losses(path: str | os.PathLike) -> list[dict]:
    return [json.loads(raw) for raw in Path(path).read_text().splitlines() if raw.strip()]
