"""The takeover-to-weights latency: from a takeover at an actor to weights trained on it driving every actor.

Five events, each a metrics message on the putter's own key (``<role>/<id>/metrics``,
`common.codec.MetricsMessage`) whose values are named ``latency/<kind>/<field>``, put
as it happens with the putter's wall clock (``time.time()``, field ``at``):

- ``takeover`` (an actor, at the first step of each takeover while the policy drives):
  the episode and step;
- ``swapped`` (an actor, when it swaps in weights): the version;
- ``stored`` (the learner, when a segment joins the data set): the segment's actor,
  episode, first and last step, and ``count``, the data set's segments with it;
- ``sampled`` (the learner, when a gradient step draws from a sampler rebuilt over new
  segments): ``count``, the segments it draws from;
- ``published`` (the learner, when it publishes a version): the version and ``count``,
  the segments its round's last step drew from.

`join` links them per takeover: the stored segment holding the takeover's step, the
first sampler over at least that segment's count (the segment is in a round), the first
version published from such a sampler, and the time the last of the given actors had
swapped in that version or a later one. `summarize` gives p50, p90 and max of the total
and of its four parts::

    latencies, pending = join(events, actors={"car-0", "car-1"})
    summarize(latencies)["total"]       # {"p50": 4.1, "p90": 7.3, "max": 8.8}, s

Clocks: the takeover and the swaps are timed by the actors' clocks, the rest by the
learner's. Every process of one host reads the same clock; across hosts, takeover →
stored and published → swapped include the offset between the two hosts' clocks (NTP
keeps it to milliseconds; unsynchronised, the parts are meaningless, the total across
them too).
"""

from __future__ import annotations

import math
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass

PREFIX = "latency/"


@dataclass(frozen=True)
class Takeover:
    actor: str
    episode: int
    step: int
    at: float


@dataclass(frozen=True)
class Swapped:
    actor: str
    version: int
    at: float


@dataclass(frozen=True)
class Stored:
    actor: str
    episode: int
    first_step: int
    last_step: int
    count: int
    """The data set's segments once this one joined it."""
    at: float


@dataclass(frozen=True)
class Sampled:
    count: int
    """The segments the rebuilt sampler draws from."""
    at: float


@dataclass(frozen=True)
class Published:
    version: int
    count: int
    """The segments the sampler of the round's last gradient step drew from."""
    at: float


Event = Takeover | Swapped | Stored | Sampled | Published

_FIELDS: dict[str, tuple[type, dict[str, type]]] = {
    # kind: (event, its fields and their types besides the sender's id)
    "takeover": (Takeover, {"episode": int, "step": int, "at": float}),
    "swapped": (Swapped, {"version": int, "at": float}),
    "stored": (Stored, {"actor": str, "episode": int, "first_step": int, "last_step": int, "count": int, "at": float}),
    "sampled": (Sampled, {"count": int, "at": float}),
    "published": (Published, {"version": int, "count": int, "at": float}),
}
_SENDER_IS_ACTOR = ("takeover", "swapped")
"""Kinds whose actor is the one that put them (the id of the metrics message)."""


# -- the events as metrics values -------------------------------------------------------------


def _values(kind: str, **fields) -> dict:
    return {f"{PREFIX}{kind}/{name}": value for name, value in fields.items()}


def takeover(episode: int, step: int, at: float) -> dict:
    return _values("takeover", episode=int(episode), step=int(step), at=float(at))


def swapped(version: int, at: float) -> dict:
    return _values("swapped", version=int(version), at=float(at))


def stored(actor: str, episode: int, first_step: int, last_step: int, count: int, at: float) -> dict:
    return _values("stored", actor=actor, episode=int(episode), first_step=int(first_step), last_step=int(last_step), count=int(count), at=float(at))


def sampled(count: int, at: float) -> dict:
    return _values("sampled", count=int(count), at=float(at))


def published(version: int, count: int, at: float) -> dict:
    return _values("published", version=int(version), count=int(count), at=float(at))


def parse(role: str, ident: str, values: Mapping) -> Event | None:
    """The event a metrics message carries, or None: none, or one with a field missing or of the wrong type."""
    for kind, (event, fields) in _FIELDS.items():
        if f"{PREFIX}{kind}/at" not in values:
            continue
        got = {name: values.get(f"{PREFIX}{kind}/{name}") for name in fields}
        if not all(_is(got[name], t) for name, t in fields.items()):
            return None
        if kind in _SENDER_IS_ACTOR:
            if role != "actor":
                return None
            got["actor"] = ident
        elif role != "learner":
            return None
        return event(**got)
    return None


def _is(value, t: type) -> bool:
    if t is float:
        return type(value) in (int, float) and math.isfinite(value)
    return type(value) is t


# -- the join ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class TakeoverLatency:
    """One takeover's way into every actor's weights; times in s of the clock its events name."""

    actor: str
    episode: int
    step: int
    last_step: int
    """The last step of the takeover's segment: how far the cut drove on before it was sent."""
    version: int
    """The first version trained on a store holding the takeover's segment."""
    takeover_at: float
    stored_at: float
    sampled_at: float
    """When the first gradient step drew from a sampler holding the segment."""
    published_at: float
    swapped_at: float
    """When the last of the actors had swapped in `version` or a later one."""

    @property
    def parts(self) -> dict[str, float]:
        """The total and its four parts, s."""
        return {
            "takeover_to_stored": self.stored_at - self.takeover_at,
            "stored_to_round": self.sampled_at - self.stored_at,
            "round_to_published": self.published_at - self.sampled_at,
            "published_to_swapped": self.swapped_at - self.published_at,
            "total": self.swapped_at - self.takeover_at,
        }


PARTS = ("takeover_to_stored", "stored_to_round", "round_to_published", "published_to_swapped", "total")
LABELS = {
    "takeover_to_stored": "takeover -> stored",
    "stored_to_round": "stored -> in a round",
    "round_to_published": "in a round -> published",
    "published_to_swapped": "published -> swapped everywhere",
    "total": "takeover -> swapped everywhere",
}


def join(events: Iterable[Event], actors: Collection[str]) -> tuple[list[TakeoverLatency], int]:
    """Each takeover's latency, in takeover order, and how many takeovers are still on their way.

    A takeover is on its way while its segment is not stored, no version trained on it is
    published, or one of `actors` has not yet swapped such a version in."""
    events = list(events)
    segments = [e for e in events if isinstance(e, Stored)]
    samplers = sorted((e for e in events if isinstance(e, Sampled)), key=lambda e: e.at)
    versions = sorted((e for e in events if isinstance(e, Published)), key=lambda e: e.version)
    swaps: dict[str, list[Swapped]] = {a: [] for a in actors}
    for e in events:
        if isinstance(e, Swapped) and e.actor in swaps:
            swaps[e.actor].append(e)
    out, pending = [], 0
    for t in sorted((e for e in events if isinstance(e, Takeover)), key=lambda e: e.at):
        seg = next((s for s in segments if (s.actor, s.episode) == (t.actor, t.episode) and s.first_step <= t.step <= s.last_step), None)
        sampler = None if seg is None else next((s for s in samplers if s.count >= seg.count), None)
        version = None if seg is None else next((v for v in versions if v.count >= seg.count), None)
        swapped_at = None if version is None else _swapped_everywhere(swaps, version.version)
        if seg is None or sampler is None or version is None or swapped_at is None:
            pending += 1
            continue
        out.append(TakeoverLatency(t.actor, t.episode, t.step, seg.last_step, version.version, t.at, seg.at, sampler.at, version.at, swapped_at))
    return out, pending


def _swapped_everywhere(swaps: Mapping[str, list[Swapped]], version: int) -> float | None:
    """When the last actor had swapped in `version` or a later one; None while one has not."""
    firsts = [min((s.at for s in taken if s.version >= version), default=None) for taken in swaps.values()]
    if not firsts or any(t is None for t in firsts):
        return None
    return max(t for t in firsts if t is not None)


def percentile(values: Iterable[float], q: float) -> float:
    """The ``q`` quantile of ``values``, nearest rank from below; nan for none."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))] if ordered else float("nan")


def summarize(latencies: Iterable[TakeoverLatency]) -> dict[str, dict[str, float]]:
    """p50, p90 and max, s, of the total and of each part (`PARTS`); nan for no takeover."""
    parts = [t.parts for t in latencies]
    out = {}
    for name in PARTS:
        values = [p[name] for p in parts]
        out[name] = {"p50": percentile(values, 0.5), "p90": percentile(values, 0.9), "max": max(values, default=float("nan"))}
    return out
