"""What the learner admits into its data set: segments of the data set's shape, from the actor that sent them, within that actor's quota.

`DatasetSpec` is the shape every stored segment has, taken from the model the learner
trains (frames per observation, their side, the commands it has branches for) and
from `IngestSettings.max_segment_steps`. `spec.check(segment)` raises `SegmentRefused`
naming what does not fit (a segment of 8×8 frames in a data set of 84×84 ones once
crashed every training step); `check_sender(segment, sender)` refuses a segment whose
payload names an actor other than the one whose key it came on, or whose id is not
that actor's (another actor's id would make the real segment a "duplicate", silently
dropped). `spec.max_payload_bytes` is the largest message a segment of that shape
takes: ingest refuses a bigger payload before parsing a byte of it. `IngestQuota`
counts each actor's segments and bytes over a sliding window and refuses past
`IngestSettings`' quotas: the actor's shipper retries the segment later, so a quota
slows a flood down and loses nothing. The learner's use::

    spec = DatasetSpec.of(model_settings, ingest_settings)
    store = SegmentStore(run_dir / "dataset", admit=spec.check)    # skips stored records that do not fit
    quota = IngestQuota(ingest_settings)
    why = quota.charge(sender, len(payload))                        # None, or why it is refused
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common.codec import MAX_MESSAGE_BYTES
from common.model_settings import ModelSettings
from common.segment import Segment
from services.learner.settings import IngestSettings

STEP_BYTES = 56
"""A step's bytes in a segment message besides its frame: steps, policy version, sim time, distance (8 each), speed (4),
action and label (8 each), command, labelled, backtracked, driver (1 each)."""
MESSAGE_OVERHEAD_BYTES = 4096
"""Field names, array headers, the ids: what a segment message holds besides its arrays, with room to spare."""
MAX_SENDERS = 1024
"""Actors an `IngestQuota` keeps a window for at once; a sender beyond them waits until a window empties."""


class SegmentRefused(ValueError):
    """A valid segment that this data set does not take; the message says why."""


@dataclass(frozen=True)
class DatasetSpec:
    """The shape of every segment in one data set."""

    stack: int
    """Frames per observation."""
    frame_size: int
    """H = W of every frame, pixels."""
    n_commands: int
    """Commands 0..n-1 the policy has branches for."""
    max_steps: int
    """Longest segment, steps."""

    @classmethod
    def of(cls, model: ModelSettings, ingest: IngestSettings) -> DatasetSpec:
        return cls(model.frame_stack, model.frame_size, model.n_commands, ingest.max_segment_steps)

    @property
    def max_payload_bytes(self) -> int:
        """The largest segment message of this shape (within the codec's own cap)."""
        frames = (self.stack - 1 + self.max_steps) * self.frame_size**2
        return min(frames + STEP_BYTES * self.max_steps + MESSAGE_OVERHEAD_BYTES, MAX_MESSAGE_BYTES["segment"])

    def check(self, seg: Segment) -> None:
        """Raise `SegmentRefused` unless ``seg`` has this data set's shape."""
        where = f"segment {seg.segment_id!r}"
        if seg.stack != self.stack:
            raise SegmentRefused(f"{where}: {seg.stack} frames per observation, the data set has {self.stack}")
        side = list(seg.frames.shape[1:])
        if side != [self.frame_size, self.frame_size]:
            raise SegmentRefused(f"{where}: frames of {side[0]}x{side[1]}, the data set's are {self.frame_size}x{self.frame_size}")
        if len(seg) > self.max_steps:
            raise SegmentRefused(f"{where}: {len(seg)} steps, over the {self.max_steps} a segment may have")
        top = int(seg.command.max())
        if top >= self.n_commands:
            raise SegmentRefused(f"{where}: command {top}, the policy has branches for 0..{self.n_commands - 1}")
        if not np.isfinite(seg.label).all():  # validate() checks it too; the loss must never see a NaN
            raise SegmentRefused(f"{where}: non-finite labels")


def check_sender(seg: Segment, sender: str) -> None:
    """Raise `SegmentRefused` unless ``seg`` is ``sender``'s: its actor id, and its id under it."""
    if seg.actor_id != sender:
        raise SegmentRefused(f"segment {seg.segment_id!r} names actor {seg.actor_id!r} but came on the key of {sender!r}")
    if not seg.segment_id.startswith(f"{sender}/"):
        raise SegmentRefused(f"segment id {seg.segment_id!r} is not one of {sender!r}'s (<actor>/<episode>/<first step>)")


class IngestQuota:
    """Each actor's segments and bytes over the last `quota_window_s`; see the module docstring."""

    def __init__(self, settings: IngestSettings, clock: Callable[[], float] = time.monotonic):
        self.window_s, self.max_segments = settings.quota_window_s, settings.quota_segments
        self.max_bytes = int(settings.quota_mb * 1e6)
        self.clock = clock
        self._sent: dict[str, deque[tuple[float, int]]] = {}  # sender -> (time, bytes) of each payload charged
        self._bytes: dict[str, int] = {}

    def charge(self, sender: str, nbytes: int) -> str | None:
        """Count a payload of ``nbytes`` from ``sender``; None if it is within the quota, else why not (and nothing counted)."""
        now = self.clock()
        self._expire(now)
        sent = self._sent.get(sender)
        if sent is None and len(self._sent) >= MAX_SENDERS:
            return f"{len(self._sent)} actors are sending already, the most the learner keeps quotas for; retry later"
        count, total = (0, 0) if sent is None else (len(sent), self._bytes[sender])
        if count + 1 > self.max_segments:
            return f"over quota: {sender} sent {count} segments in the last {self.window_s:g} s (at most {self.max_segments}); retry later"
        if total + nbytes > self.max_bytes:
            sent_mb, more_mb, cap_mb = total / 1e6, nbytes / 1e6, self.max_bytes / 1e6
            return f"over quota: {sender} sent {sent_mb:.1f} MB in the last {self.window_s:g} s, {more_mb:.1f} MB more is over {cap_mb:g} MB; retry later"
        self._sent.setdefault(sender, deque()).append((now, nbytes))
        self._bytes[sender] = total + nbytes
        return None

    def usage(self, sender: str) -> tuple[int, int]:
        """(segments, bytes) charged to ``sender`` within the window."""
        self._expire(self.clock())
        return len(self._sent.get(sender, ())), self._bytes.get(sender, 0)

    def _expire(self, now: float) -> None:
        for sender in list(self._sent):
            sent = self._sent[sender]
            while sent and sent[0][0] <= now - self.window_s:
                self._bytes[sender] -= sent.popleft()[1]
            if not sent:
                del self._sent[sender], self._bytes[sender]
