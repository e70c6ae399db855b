"""Which actor ids a service keeps state for: at most a fixed number, following the actors' liveliness.

The overseer (a takeover in progress, the newest verdict) and the monitor (a plot's
buffers) keep something per actor id, and the ids come from message keys: anyone on
the bus could make up thousands. A `Roster` admits at most ``max_actors`` ids. An id
whose liveliness token is there (*alive*) stays until its token goes. An id seen only
in messages (*provisional*: an actor whose token has not arrived yet, or a made-up one)
stays at most ``grace_s`` without a token and is the first to go, oldest first, when
another needs room. An id whose token comes while every kept id is alive waits (at most
``max_actors`` of them) and is kept as soon as another's token goes. The service forgets
its state of every id `gone` returns::

    roster = Roster(RosterSettings(max_actors=256, grace_s=30.0))
    if roster.admit(actor_id, now):          # a message of actor_id: may I keep state for it?
        keep_state_for(actor_id)
    roster.on_alive(actor_id, alive, now)    # its liveliness token came or went
    roster.expire(now)                       # now and then: provisional ids past their grace
    for ident in roster.gone():
        forget(ident)
"""

from __future__ import annotations

import collections
from dataclasses import dataclass


@dataclass
class RosterSettings:
    """How many actors a service keeps state for, and how long one without a liveliness token."""

    max_actors: int = 256
    """Actor ids kept at once; past this a message of a new id is refused (counted), or an id without a token makes room."""
    grace_s: float = 30.0
    """An id seen in messages but never with a liveliness token is forgotten after this long, s."""

    def __post_init__(self):
        if self.max_actors < 1:
            raise ValueError(f"max_actors must be >= 1, got {self.max_actors}")
        if not self.grace_s > 0:
            raise ValueError(f"grace_s must be > 0, got {self.grace_s}")


@dataclass
class RosterCounters:
    refused: int = 0
    """Messages of an id that found no room (every kept id alive)."""
    evicted: int = 0
    """Provisional ids forgotten: to make room, or past their grace."""
    departed: int = 0
    """Ids forgotten because their liveliness token went."""


class Roster:
    """See the module docstring. Not thread-safe: one loop calls it."""

    def __init__(self, settings: RosterSettings | None = None):
        self.settings = settings or RosterSettings()
        self.counters = RosterCounters()
        self._alive: set[str] = set()
        self._provisional: collections.OrderedDict[str, float] = collections.OrderedDict()
        """id -> when it was first seen, oldest first."""
        self._gone: list[str] = []
        self._waiting: collections.OrderedDict[str, None] = collections.OrderedDict()
        """Ids whose token came while every kept id was alive, oldest first: kept as soon as one goes (at most ``max_actors``)."""

    def __contains__(self, ident: str) -> bool:
        return ident in self._alive or ident in self._provisional

    def __len__(self) -> int:
        return len(self._alive) + len(self._provisional)

    def is_alive(self, ident: str) -> bool:
        return ident in self._alive

    def admit(self, ident: str, now: float) -> bool:
        """A message of ``ident`` arrived: True if its state may be kept (it is kept, or found room)."""
        if ident in self:
            return True
        if not self._room(ident):
            self.counters.refused += 1
            return False
        self._provisional[ident] = now
        return True

    def on_alive(self, ident: str, alive: bool, now: float) -> None:
        """``ident``'s liveliness token came (kept while it stays, if there is room) or went (forgotten)."""
        if not alive:
            self._waiting.pop(ident, None)
            if ident in self:
                self._alive.discard(ident)
                self._provisional.pop(ident, None)
                self._gone.append(ident)
                self.counters.departed += 1
                if self._waiting:  # room now for the first alive id that found none
                    self._alive.add(self._waiting.popitem(last=False)[0])
            return
        if ident in self._alive:
            return
        if ident in self._provisional or self._room(ident):
            self._provisional.pop(ident, None)
            self._alive.add(ident)
        elif ident not in self._waiting:
            self._waiting[ident] = None
            if len(self._waiting) > self.settings.max_actors:
                self._waiting.popitem(last=False)

    def expire(self, now: float) -> None:
        """Forget the provisional ids that have had no token for ``grace_s``."""
        while self._provisional:
            ident, since = next(iter(self._provisional.items()))
            if now - since < self.settings.grace_s:
                return
            self._evict(ident)

    def gone(self) -> list[str]:
        """The ids forgotten since the last call: the service drops what it keeps for each."""
        out, self._gone = self._gone, []
        return out

    def _room(self, ident: str) -> bool:
        """Make room for ``ident`` if need be, by forgetting the oldest provisional id; False if every kept id is alive."""
        if len(self) < self.settings.max_actors:
            return True
        if not self._provisional:
            return False
        self._evict(next(iter(self._provisional)))
        return True

    def _evict(self, ident: str) -> None:
        del self._provisional[ident]
        self._gone.append(ident)
        self.counters.evicted += 1
