"""The takeover-to-weights latency, joined from hand-made events with hand-computed answers."""

import math

import pytest

from common import latency
from common.codec import decode_metrics, encode_metrics
from common.latency import Published, Sampled, Stored, Swapped, Takeover, join, percentile, summarize


def over_the_bus(role: str, ident: str, values: dict):
    """An event as a listener gets it: encoded as a metrics message, decoded, parsed."""
    m = decode_metrics(encode_metrics(role, ident, values))
    return latency.parse(m.role, m.id, m.values)


def scene():
    """Two actors; car-0 takes over at t=100 (episode 3, step 40), car-1 at t=103 (episode 7, step 12).

    car-0's segment (steps 35..60) is the data set's 5th, stored at 102.0; car-1's (steps 7..30) its
    6th, stored at 106.5. A round's sampler is rebuilt over 5 segments at 102.4 and over 6 at 107.0;
    version 4 is published at 105.0 from 5 segments, version 5 at 109.0 from 6. car-0 swaps v4 in at
    105.02 and v5 at 109.03, car-1 v4 at 105.05 and v5 at 109.01."""
    return [
        over_the_bus("actor", "car-0", latency.takeover(3, 40, 100.0)),
        over_the_bus("actor", "car-1", latency.takeover(7, 12, 103.0)),
        over_the_bus("learner", "main", latency.stored("car-0", 3, 35, 60, 5, 102.0)),
        over_the_bus("learner", "main", latency.sampled(5, 102.4)),
        over_the_bus("learner", "main", latency.published(4, 5, 105.0)),
        over_the_bus("actor", "car-0", latency.swapped(4, 105.02)),
        over_the_bus("actor", "car-1", latency.swapped(4, 105.05)),
        over_the_bus("learner", "main", latency.stored("car-1", 7, 7, 30, 6, 106.5)),
        over_the_bus("learner", "main", latency.sampled(6, 107.0)),
        over_the_bus("learner", "main", latency.published(5, 6, 109.0)),
        over_the_bus("actor", "car-1", latency.swapped(5, 109.01)),
        over_the_bus("actor", "car-0", latency.swapped(5, 109.03)),
    ]


def test_events_survive_the_metrics_message_and_name_their_sender():
    events = scene()
    assert events[0] == Takeover("car-0", 3, 40, 100.0)
    assert events[2] == Stored("car-0", 3, 35, 60, 5, 102.0)
    assert events[3] == Sampled(5, 102.4) and events[4] == Published(4, 5, 105.0)
    assert events[5] == Swapped("car-0", 4, 105.02)


def test_each_takeover_is_joined_through_its_segment_round_version_and_last_swap():
    got, pending = join(scene(), actors={"car-0", "car-1"})
    assert pending == 0
    first, second = got
    assert (first.actor, first.version, second.actor, second.version) == ("car-0", 4, "car-1", 5)
    assert first.parts == pytest.approx(
        {"takeover_to_stored": 2.0, "stored_to_round": 0.4, "round_to_published": 2.6, "published_to_swapped": 0.05, "total": 5.05}
    )
    assert second.parts == pytest.approx(
        {"takeover_to_stored": 3.5, "stored_to_round": 0.5, "round_to_published": 2.0, "published_to_swapped": 0.03, "total": 6.03}
    )
    assert sum(v for k, v in first.parts.items() if k != "total") == pytest.approx(first.parts["total"])


def test_a_takeover_waits_for_every_actor_and_a_later_version_counts():
    events = [e for e in scene() if e != Swapped("car-1", 4, 105.05)]
    got, pending = join(events, actors={"car-0", "car-1"})
    # car-1 never took v4, but v5 (trained on car-0's segment too) reached it at 109.01; car-0 had v4 at 105.02
    assert pending == 0 and got[0].swapped_at == pytest.approx(109.01) and got[0].version == 4
    # an actor that never swaps anything holds every takeover back
    got, pending = join(scene(), actors={"car-0", "car-1", "car-2"})
    assert (got, pending) == ([], 2)


def test_takeovers_still_on_their_way_are_counted_not_joined():
    events = scene()
    unstored = events + [over_the_bus("actor", "car-0", latency.takeover(3, 61, 110.0))]  # after the stored segment's last step
    got, pending = join(unstored, actors={"car-0", "car-1"})
    assert (len(got), pending) == (2, 1)
    unpublished = [e for e in events if e != Published(5, 6, 109.0)]  # car-1's segment is in a round, not yet in a version
    got, pending = join(unpublished, actors={"car-0", "car-1"})
    assert ([t.actor for t in got], pending) == (["car-0"], 1)


def test_bad_events_are_none():
    assert latency.parse("actor", "car-0", {"iteration": 2, "phase": "drive"}) is None  # a progress message
    assert latency.parse("learner", "main", latency.takeover(1, 2, 3.0)) is None  # an actor's event from the learner
    assert latency.parse("actor", "car-0", latency.stored("car-0", 1, 2, 3, 4, 5.0)) is None  # and the other way round
    assert latency.parse("actor", "car-0", {**latency.takeover(1, 2, 3.0), "latency/takeover/step": "two"}) is None
    assert latency.parse("actor", "car-0", {**latency.swapped(1, 3.0), "latency/swapped/at": math.inf}) is None
    assert latency.parse("actor", "car-0", {"latency/swapped/at": 3.0}) is None  # no version


def test_percentiles_and_summary():
    assert percentile([5.0, 1.0, 3.0, 2.0, 4.0], 0.5) == 3.0
    assert percentile([float(i) for i in range(1, 11)], 0.9) == 10.0
    assert math.isnan(percentile([], 0.5))
    s = summarize(join(scene(), actors={"car-0", "car-1"})[0])
    assert s["total"] == pytest.approx({"p50": 6.03, "p90": 6.03, "max": 6.03})
    assert s["takeover_to_stored"] == pytest.approx({"p50": 3.5, "p90": 3.5, "max": 3.5})
    assert s["round_to_published"]["max"] == pytest.approx(2.6)
    assert all(math.isnan(v) for v in summarize([])["total"].values())
