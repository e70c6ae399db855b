"""The overseer's inbox: the newest state of each actor, live actors first, bounded.

Zenoh's callback `offer`s every state sample under its actor's id and never blocks; the
overseer's loop `take`s them. Only the newest state of an id waits: a newer one replaces
it in its place in line (a lockstep actor has one state out at a time; in real time the
newest is the one to judge). Ids the loop has marked `prefer` (their liveliness token
is there) are served before any other, so a flood of states under made-up ids cannot
delay a real actor's verdict by more than one state; the others wait in a line of at
most ``capacity`` ids, and when it is full the oldest is dropped (counted)::

    inbox = StateInbox(capacity=1024)
    inbox.offer("car-0", sample)                 # Zenoh's thread
    inbox.prefer("car-0", True)                  # the loop, on its liveliness token
    item = inbox.take(timeout=0.1)               # the loop: (id, sample) or None
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass


@dataclass
class InboxCounters:
    offered: int = 0
    superseded: int = 0
    """States replaced by a newer one of the same id before they were judged."""
    dropped: int = 0
    """States dropped because the line of ids without a token was full (oldest first)."""


class StateInbox:
    """See the module docstring. Thread-safe."""

    def __init__(self, capacity: int = 1024):
        if capacity < 1:
            raise ValueError(f"inbox capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.counters = InboxCounters()
        self._cond = threading.Condition(threading.Lock())
        self._preferred: set[str] = set()
        self._first: collections.OrderedDict[str, object] = collections.OrderedDict()
        self._rest: collections.OrderedDict[str, object] = collections.OrderedDict()

    def offer(self, ident: str, item: object) -> None:
        """Queue ``item`` as ``ident``'s newest state; never blocks."""
        with self._cond:
            self.counters.offered += 1
            line = self._first if ident in self._preferred else self._rest
            if ident in line:
                self.counters.superseded += 1
            line[ident] = item  # an id already waiting keeps its place
            if len(self._rest) > self.capacity:
                self._rest.popitem(last=False)
                self.counters.dropped += 1
            self._cond.notify()

    def take(self, timeout: float) -> tuple[str, object] | None:
        """The next (id, state): preferred ids first, each line oldest first; None after ``timeout`` s of nothing."""
        with self._cond:
            if not self._first and not self._rest and timeout > 0:
                self._cond.wait(timeout)
            for line in (self._first, self._rest):
                if line:
                    return line.popitem(last=False)
            return None

    def prefer(self, ident: str, preferred: bool) -> None:
        """Serve ``ident`` first (its token is there) or no longer; a state waiting moves with it."""
        with self._cond:
            if preferred:
                self._preferred.add(ident)
                source, target = self._rest, self._first
            else:
                self._preferred.discard(ident)
                source, target = self._first, self._rest
            if ident in source:
                target[ident] = source.pop(ident)

    def discard(self, ident: str) -> None:
        """Drop ``ident`` entirely: its waiting state and its preference."""
        with self._cond:
            self._preferred.discard(ident)
            self._first.pop(ident, None)
            self._rest.pop(ident, None)

    def __len__(self) -> int:
        with self._cond:
            return len(self._first) + len(self._rest)
