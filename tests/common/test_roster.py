"""`Roster`: which actor ids a service keeps state for - bounded, following liveliness (pure logic)."""

from __future__ import annotations

import pytest

from common.roster import Roster, RosterSettings


def test_ids_with_a_token_stay_provisional_ones_make_room_oldest_first_and_expire():
    r = Roster(RosterSettings(max_actors=3, grace_s=10.0))
    r.on_alive("car-0", True, 0.0)
    assert r.admit("car-0", 0.0) and r.is_alive("car-0")
    assert r.admit("x1", 1.0) and r.admit("x2", 2.0) and not r.is_alive("x1")  # seen in messages only: provisional
    assert r.admit("x3", 3.0)  # full: the oldest provisional id made room
    assert r.gone() == ["x1"] and set(r._provisional) == {"x2", "x3"}
    r.on_alive("x2", True, 4.0)  # its token came: kept like car-0
    assert r.admit("x4", 5.0) and r.gone() == ["x3"]
    r.on_alive("x5", True, 6.0)  # a token, and room made from the last provisional id
    assert r.gone() == ["x4"] and r.is_alive("x5")
    assert not r.admit("x6", 7.0) and r.counters.refused == 1  # every kept id alive: refused, counted
    r.expire(100.0)
    assert r.gone() == [] and len(r) == 3  # ids with tokens never expire
    assert (r.counters.evicted, r.counters.departed) == (3, 0)


def test_a_provisional_id_expires_after_its_grace_and_a_gone_token_forgets_its_id():
    r = Roster(RosterSettings(max_actors=10, grace_s=5.0))
    r.admit("late-token", 0.0)
    r.admit("forged", 1.0)
    r.on_alive("late-token", True, 2.0)
    r.expire(5.5)
    assert r.gone() == [] and "forged" in r
    r.expire(6.0)
    assert r.gone() == ["forged"] and "late-token" in r
    r.on_alive("late-token", False, 7.0)
    assert r.gone() == ["late-token"] and len(r) == 0 and r.counters.departed == 1
    r.on_alive("never-seen", False, 8.0)  # a token that goes before any message: nothing to forget
    assert r.gone() == []


def test_an_id_whose_token_comes_when_all_are_alive_waits_for_room():
    r = Roster(RosterSettings(max_actors=2, grace_s=5.0))
    for ident in ("a", "b", "c", "d"):
        r.on_alive(ident, True, 0.0)
    assert [r.is_alive(i) for i in "abcd"] == [True, True, False, False]
    r.on_alive("c", False, 1.0)  # c gives up waiting: d is next
    r.on_alive("a", False, 2.0)
    assert r.gone() == ["a"] and r.is_alive("d") and not r.is_alive("c")
    waiting = Roster(RosterSettings(max_actors=1))
    for i in range(10):
        waiting.on_alive(f"w{i}", True, 0.0)
    assert len(waiting._waiting) == 1  # the waiting line is bounded too


def test_settings_are_checked():
    with pytest.raises(ValueError, match="max_actors"):
        RosterSettings(max_actors=0)
    with pytest.raises(ValueError, match="grace_s"):
        RosterSettings(grace_s=0.0)
