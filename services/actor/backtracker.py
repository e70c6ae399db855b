"""Backtracking (the paper's Algorithm 1) and the three collection modes, as an adder.

The `Backtracker` sees every step an actor takes and cuts the steps its collection
mode keeps into `Segment`s, which it hands to a sink (the learner's ingest, a list in
a test). In Acme's terms it is an adder::

    backtracker = Backtracker(BacktrackSettings(mode="lbb", m=5, k=5), sink=send, actor_id="car-0")
    backtracker.add_first(episode)
    for each step t:  backtracker.add(Step(obs_t, c_t, executed a_t, driver, ...))
    backtracker.reset()          # episode over: flush, look-ahead truncated at the boundary

Modes (`common.collection.Mode`):

- ``demo``: every step, labelled with the executed action, cut into chunks of
  ``demo_segment_steps``.
- ``col`` (Cycle-of-Learning): the steps the expert drove.
- ``lbb`` (Learning by Backtracking): the expert's steps, plus up to M policy steps
  before each takeover relabelled by `backtrack` towards the expert's first action,
  plus M' policy steps after it labelled with what was executed.
- ``dagger``: every step, labelled with the expert's action: its own where it drove,
  what it would have done (`Step.expert_opinion`) where the policy drove.
- ``lfd``: as ``demo`` (its drives are the expert's demonstrations).

Every segment carries k steps of unlabelled look-ahead after its last labelled step
(fewer at the end of an episode, never across it). Takeovers close enough that their
windows would overlap go into one segment, so no step is labelled twice or lost; the
pre-takeover window never reaches back past the previous takeover's expert steps, nor
into a segment already sent. Asked to (``piece_steps``; the async schedule's actors
do), a cut that a long takeover, or takeovers in a row, keep open is sent in pieces
(`PIECE_STEPS`): once at least that many of its steps have labels
no later takeover can change, and k steps beyond them exist, those steps go out as a
segment with that look-ahead, and the cut goes on from its next labelled step. The labels
are those of the unsplit cut, and each labelled step keeps its k steps of look-ahead, so
training draws the same (step, label) pairs; what changes is that a takeover reaches the
learner within about `PIECE_STEPS` steps of its start rather than when the run of
takeovers ends (the async schedule's latency, common/latency.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common.collection import BacktrackSettings
from common.driving import BRAKE, DRIVER_EXPERT
from common.segment import Segment

PIECE_STEPS = 25
"""col and lbb, async: a cut sends the steps whose labels are final once there are this many (5 s at 5 Hz)."""


@dataclass
class Step:
    """One step of one episode as the actor lived it."""

    step: int
    frames: np.ndarray
    """o_t: uint8 [stack, H, W], newest frame last."""
    speed: float
    command: int
    action: np.ndarray
    """The executed [steer, brake] (the expert's a*_t when the expert drove)."""
    driver: int
    policy_version: int
    sim_time: float
    distance: float
    expert_action: np.ndarray | None = None
    """What the expert meant when it drove, if not exactly `action`: a demonstration with
    injected steering noise executes the noisy action but is labelled with the clean one."""

    expert_opinion: np.ndarray | None = None
    """What the expert would have done at a step the policy drove (the dagger mode's label), where asked."""

    @property
    def target(self) -> np.ndarray:
        """The label of this step when kept as is: the expert's intent, else what was executed."""
        return self.action if self.expert_action is None else self.expert_action


def backtrack(a_star: np.ndarray, a_anchor: np.ndarray, j: int, m: int) -> np.ndarray:
    """Backtrack(a*_t, a_{t-m}, j): the relabelled action of the step j back from the takeover.

    a_{t-j} = a_{t-m} + (a*_t - a_{t-m}) · (m - j) / m, for j = 1..m; the brake is
    binary, 1 where the interpolated value is >= 0.5.
    """
    if not 1 <= j <= m:
        raise ValueError(f"j={j} outside 1..{m}")
    a = a_anchor + (a_star - a_anchor) * (m - j) / m
    a = np.asarray(a, dtype=np.float32).copy()
    a[BRAKE] = 1.0 if a[BRAKE] >= 0.5 else 0.0
    return a


@dataclass
class _Cut:
    """A segment being assembled: its first step and the labels given so far."""

    start: int
    labels: dict[int, tuple[np.ndarray, bool]] = field(default_factory=dict)
    last_expert: int | None = None
    post_left: int = 0

    @property
    def last_labelled(self) -> int:
        return max(self.labels)


class Backtracker:
    """The actor's adder; see the module docstring."""

    def __init__(self, settings: BacktrackSettings, sink: Callable[[Segment], None], actor_id: str, piece_steps: int | None = None):
        """`piece_steps`: send a long cut in pieces of at least this many steps (`PIECE_STEPS`); None: whole, however long."""
        self.settings = settings
        self.sink = sink
        self.actor_id = actor_id
        self.piece_steps = piece_steps
        self._episode: int | None = None
        self._buffer: dict[int, Step] = {}
        self._open: _Cut | None = None
        self._waiting: list[_Cut] = []  # labels fixed, look-ahead still to come
        self._sent_until = -1  # no step at or before this may be labelled again
        self._last = -1

    # -- adder API ---------------------------------------------------------------------
    def add_first(self, episode: int) -> None:
        """Begin an episode (ends the previous one if reset() was not called)."""
        if self._episode is not None:
            self.reset()
        self._episode = episode

    def add(self, step: Step) -> None:
        if self._episode is None:
            raise RuntimeError("add() before add_first()")
        if self._last >= 0 and step.step != self._last + 1:
            raise ValueError(f"step {step.step} does not follow step {self._last}")
        self._last = step.step
        self._buffer[step.step] = step
        mode = self.settings.mode
        if mode in ("demo", "lfd"):
            self._add_demo(step)
        elif mode == "dagger":
            self._add_dagger(step)
        elif step.driver == DRIVER_EXPERT:
            self._add_expert(step)
        elif self._open is not None:
            self._add_after_takeover(self._open, step)
        if self._open is not None and mode in ("col", "lbb"):
            self._send_final_piece(self._open)
        self._emit_ready()
        self._trim()

    def reset(self) -> None:
        """End the episode: send what is pending with the look-ahead that exists."""
        if self._open is not None and self._open.labels:
            self._waiting.append(self._open)
        self._open = None
        for cut in self._waiting:
            self._emit(cut, end=self._last)
        self._waiting = []
        self._buffer.clear()
        self._episode, self._sent_until, self._last = None, -1, -1

    # -- the modes -------------------------------------------------------------------
    def _add_demo(self, step: Step) -> None:
        if self._open is None:
            self._open = _Cut(start=step.step)
        self._open.labels[step.step] = (step.target, False)
        if len(self._open.labels) >= self.settings.demo_segment_steps:
            self._waiting.append(self._open)
            self._open = None

    def _add_dagger(self, step: Step) -> None:
        """Every step, labelled with the expert's action: its own where it drove, its opinion where the policy did
        (a policy step without one stays unlabelled context)."""
        if self._open is None:
            self._open = _Cut(start=step.step)
        label = step.target if step.driver == DRIVER_EXPERT else step.expert_opinion
        if label is not None:
            self._open.labels[step.step] = (label, False)
        if step.step - self._open.start + 1 >= self.settings.demo_segment_steps and self._open.labels:
            self._waiting.append(self._open)
            self._open = None

    def _add_expert(self, step: Step) -> None:
        t, cut = step.step, self._open
        if cut is None or cut.last_expert != t - 1:  # a takeover starts at t
            # The pre-window stops at the previous takeover's last expert step, or at
            # what was already sent, or at the start of the episode.
            floor = self._sent_until if cut is None or cut.last_expert is None else cut.last_expert
            first = max(t - self.settings.m, floor + 1, min(self._buffer)) if self.settings.mode == "lbb" else t
            if cut is None:
                cut = self._open = _Cut(start=first)
            cut.start = min(cut.start, first)  # a cut that sent a piece may go on from a later step
            self._relabel_before(cut, first, t, step.target)
        cut.labels[t] = (step.target, False)
        cut.last_expert = t
        cut.post_left = self.settings.post if self.settings.mode == "lbb" else 0

    def _add_after_takeover(self, cut: _Cut, step: Step) -> None:
        t = step.step
        if cut.post_left > 0:
            cut.labels[t] = (step.action, False)
            cut.post_left -= 1
        # Keep the cut open while a next takeover's pre-window could still reach it.
        reach = self.settings.k if self.settings.mode == "col" else max(self.settings.k, self.settings.m)
        if cut.post_left == 0 and t - cut.last_labelled >= reach:
            self._waiting.append(cut)
            self._open = None

    def _send_final_piece(self, cut: _Cut) -> None:
        """Send the front of an open cut once `piece_steps` of its steps have final labels and their look-ahead exists.

        A later takeover relabels at most M steps before it and never at or before the
        cut's last expert step, so labels up to max(last expert step, newest step - M) are
        final (col relabels nothing: all are)."""
        if self.piece_steps is None:
            return
        s = self.settings
        final = self._last if s.mode == "col" else max(cut.last_expert if cut.last_expert is not None else -1, self._last - s.m)
        end = min(final, self._last - s.k)
        rest = {i: v for i, v in cut.labels.items() if i > end}
        if end - cut.start + 1 < self.piece_steps or not rest or len(rest) == len(cut.labels):
            return  # too short yet, or it closes as it is
        piece = _Cut(start=cut.start, labels={i: v for i, v in cut.labels.items() if i <= end})
        self._emit(piece, end=piece.last_labelled + s.k)
        cut.start, cut.labels = min(rest), rest

    def _relabel_before(self, cut: _Cut, first: int, t: int, a_star: np.ndarray) -> None:
        """Label steps first..t-1 with Backtrack(a*_t, a_first, j); a_first is the anchor a_{t-m}."""
        m = t - first
        if m <= 0:
            return
        anchor = self._buffer[first].action
        for i in range(first, t):
            cut.labels[i] = (backtrack(a_star, anchor, t - i, m), True)

    # -- emitting ---------------------------------------------------------------------
    def _emit_ready(self) -> None:
        k = self.settings.k
        ready = [c for c in self._waiting if c.last_labelled + k <= self._last]
        for cut in ready:
            self._emit(cut, end=cut.last_labelled + k)
            self._waiting.remove(cut)

    def _emit(self, cut: _Cut, end: int) -> None:
        assert self._episode is not None, "cuts exist only inside an episode"
        steps = [self._buffer[i] for i in range(cut.start, end + 1)]
        n = len(steps)
        label = np.array([s.action for s in steps], dtype=np.float32)
        labelled = np.zeros(n, dtype=bool)
        backtracked = np.zeros(n, dtype=bool)
        for i, (a, was_backtracked) in cut.labels.items():
            label[i - cut.start] = a
            labelled[i - cut.start] = True
            backtracked[i - cut.start] = was_backtracked
        first = steps[0].frames
        frames = np.concatenate([first[:-1], np.stack([s.frames[-1] for s in steps])])
        segment = Segment(
            segment_id=f"{self.actor_id}/{self._episode}/{cut.start}",
            actor_id=self.actor_id,
            episode=int(self._episode),
            mode=self.settings.mode,
            stack=int(first.shape[0]),
            steps=np.array([s.step for s in steps], dtype=np.int64),
            frames=np.ascontiguousarray(frames, dtype=np.uint8),
            speed=np.array([s.speed for s in steps], dtype=np.float32),
            command=np.array([s.command for s in steps], dtype=np.int8),
            action=np.array([s.action for s in steps], dtype=np.float32),
            label=label,
            labelled=labelled,
            backtracked=backtracked,
            driver=np.array([s.driver for s in steps], dtype=np.uint8),
            policy_version=np.array([s.policy_version for s in steps], dtype=np.int64),
            sim_time=np.array([s.sim_time for s in steps], dtype=np.float64),
            distance=np.array([s.distance for s in steps], dtype=np.float64),
        )
        self._sent_until = max(self._sent_until, cut.last_labelled)
        self.sink(segment)

    def _trim(self) -> None:
        """Forget steps no segment can still need."""
        keep_from = self._last - self.settings.m
        for cut in ([self._open] if self._open else []) + self._waiting:
            keep_from = min(keep_from, cut.start)
        for i in [i for i in self._buffer if i < keep_from]:
            del self._buffer[i]
