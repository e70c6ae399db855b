"""A segment: a contiguous run of one episode's steps that the actor sends to the learner.

Steps are indexed 0..L-1 within the segment (``steps`` holds the episode step
numbers, consecutive). Some are *labelled* (training targets); the rest are context:
the k steps of look-ahead after the last labelled step, which the sub-goal policy
needs for o_{t+k}, and any unlabelled steps between two takeovers of one segment.

Frames are stored compactly: ``frames`` holds ``stack - 1`` frames of history
followed by the newest frame of each step, so the observation stack of step i is
``frames[i : i + stack]`` (see `Segment.observation`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass
class Segment:
    segment_id: str
    """Unique and deterministic: "<actor_id>/<episode>/<first step>"."""
    actor_id: str
    episode: int
    mode: str
    """Collection mode that cut it: demo, col, lbb, dagger or lfd."""
    stack: int
    """Frames per observation."""
    steps: np.ndarray
    """int64 [L]: episode step index of each step."""
    frames: np.ndarray
    """uint8 [stack - 1 + L, H, W]."""
    speed: np.ndarray
    """float32 [L], m/s."""
    command: np.ndarray
    """int8 [L]: c_t."""
    action: np.ndarray
    """float32 [L, 2]: the executed [steer, brake]."""
    label: np.ndarray
    """float32 [L, 2]: the training target (executed action, or the backtracked relabel); meaningful where labelled."""
    labelled: np.ndarray
    """bool [L]."""
    backtracked: np.ndarray
    """bool [L]: the label is Backtrack(a*_t, a_{t-M}, j), not the executed action."""
    driver: np.ndarray
    """uint8 [L]: DRIVER_POLICY or DRIVER_EXPERT."""
    policy_version: np.ndarray
    """int64 [L]: version of the weights that drove each step."""
    sim_time: np.ndarray
    """float64 [L], s since episode start."""
    distance: np.ndarray
    """float64 [L], m since episode start."""

    def __len__(self) -> int:
        return int(self.steps.shape[0])

    @property
    def n_labelled(self) -> int:
        return int(self.labelled.sum())

    @property
    def version(self) -> int:
        """The oldest policy version that drove any step (what policy lag is counted from)."""
        return int(self.policy_version.min())

    def observation(self, i: int) -> np.ndarray:
        """The frame stack o_i of segment step i, uint8 [stack, H, W]."""
        return self.frames[i : i + self.stack]

    def validate(self) -> None:
        """Raise ValueError unless every array has the shape, dtype and range a segment needs."""
        n = len(self)
        if n == 0:
            raise ValueError("segment has no steps")
        if self.stack < 1:
            raise ValueError("stack must be >= 1")
        expect = {
            "steps": ((n,), np.int64),
            "speed": ((n,), np.float32),
            "command": ((n,), np.int8),
            "action": ((n, 2), np.float32),
            "label": ((n, 2), np.float32),
            "labelled": ((n,), np.bool_),
            "backtracked": ((n,), np.bool_),
            "driver": ((n,), np.uint8),
            "policy_version": ((n,), np.int64),
            "sim_time": ((n,), np.float64),
            "distance": ((n,), np.float64),
        }
        for name, (shape, dtype) in expect.items():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != dtype:
                got = (getattr(a, "shape", None), getattr(a, "dtype", type(a)))
                raise ValueError(f"segment field {name}: expected {shape} {np.dtype(dtype)}, got {got}")
        f = self.frames
        if not isinstance(f, np.ndarray) or f.dtype != np.uint8 or f.ndim != 3 or f.shape[0] != self.stack - 1 + n:
            raise ValueError(f"segment frames: expected uint8 [{self.stack - 1 + n}, H, W], got {getattr(f, 'shape', None)}")
        for name in ("speed", "action", "label", "sim_time", "distance"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"segment field {name} has non-finite values")
        if np.any(np.diff(self.steps) != 1):
            raise ValueError("segment steps are not consecutive")
        if not np.all(np.isin(self.command, (0, 1, 2, 3))):
            raise ValueError("segment command outside 0..3")
        if not np.all(np.isin(self.driver, (0, 1))):
            raise ValueError("segment driver outside {0, 1}")
        lab = self.label[self.labelled]
        if lab.size and (np.any(np.abs(lab[:, 0]) > 1) or not np.all(np.isin(lab[:, 1], (0.0, 1.0)))):
            raise ValueError("segment labels outside steer [-1, 1], brake {0, 1}")
        if np.any(self.backtracked & ~self.labelled):
            raise ValueError("a backtracked step must be labelled")
        if not self.labelled.any():
            raise ValueError("segment has no labelled step")

    def equals(self, other: Segment) -> bool:
        """Field-by-field equality (arrays compared exactly)."""
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if not (isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)):
                    return False
            elif a != b:
                return False
        return True
