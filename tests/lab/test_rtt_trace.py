"""The verdict round trip's trace: its legs joined from both processes' stamps, and a real trace over a router."""

import math

import pytest

from services.lab.proofs.rtt_trace import LEGS, breakdown, trace


def test_the_legs_are_joined_by_step_and_only_steps_both_sides_stamped_count():
    actor = {s: {"sent": 10.0 * s, "arrived": 10.0 * s + 0.004, "returned": 10.0 * s + 0.005} for s in range(3)}
    overseer = {s: {"offered": 10.0 * s + 0.001, "taken": 10.0 * s + 0.0015, "judged": 10.0 * s + 0.002, "put": 10.0 * s + 0.003} for s in (1, 2, 7)}
    b = breakdown(actor, overseer)
    assert b["steps"] == 2  # steps 1 and 2; 0 and 7 lack one side
    assert b["sent-offered"]["p50"] == pytest.approx(1.0) and b["offered-taken"]["p50"] == pytest.approx(0.5)
    assert b["taken-judged"]["p50"] == pytest.approx(0.5) and b["judged-put"]["p50"] == pytest.approx(1.0)
    assert b["put-arrived"]["p50"] == pytest.approx(1.0) and b["arrived-returned"]["p50"] == pytest.approx(1.0)
    assert b["sent-returned"] == pytest.approx({"p50": 5.0, "p99": 5.0})


def test_a_real_round_trip_is_traced_leg_by_leg_and_the_legs_add_up():
    b = trace(steps=80, period_s=0.01)
    assert b["steps"] == 60  # the first 20 warm up
    legs = sum(b[f"{a}-{z}"]["p50"] for a, z in LEGS)
    whole = b["sent-returned"]["p50"]
    assert all(math.isfinite(b[f"{a}-{z}"]["p50"]) for a, z in LEGS)
    assert 0 < whole < 100 and b["sent-offered"]["p50"] > 0 and b["arrived-returned"]["p50"] > 0
    assert legs == pytest.approx(whole, rel=0.5)  # medians of parts need not add to the median of the whole, but come near
