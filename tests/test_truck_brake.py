"""The truck brakes within 300 ms of its overseer falling silent, whatever the cause, and a slow subscriber is no cause.

A real truck-backend actor (its servo controller a pseudo-terminal, its camera a replay,
watchdog 0.2 s as deployed) drives a demonstration under the simulated overseer
(`fault_helpers.BrakeBench`). Each trial times the first brake line after one fault:
the overseer killed (its liveliness token goes: the truck brakes at once), the truck's
link dropped without a word (the watchdog: heartbeats stop), the overseer paused
(SIGSTOP: alive, silent; the watchdog). Every trial must brake within 300 ms. Then a
monitor paused under a flood: the verdicts keep coming and the truck never brakes.
`tools/fault_figures.py` runs more trials and draws the distribution.
"""

from __future__ import annotations

from fault_helpers import CAUSES, BrakeBench

TRIALS = 4
LIMIT_MS = 300.0


def test_the_truck_brakes_within_300_ms_of_each_fault_and_a_paused_subscriber_brakes_nothing(tmp_path):
    with BrakeBench(tmp_path) as bench:
        got = {cause: [bench.trial(cause) for _ in range(TRIALS)] for cause in CAUSES}
        brakes, cruises = bench.paused_subscriber(3.0)
        log = bench.cluster.log("truck")
    for cause, ms in got.items():
        print(f"{cause}: brake after {', '.join(f'{x:.0f}' for x in ms)} ms (max {max(ms):.0f})")
    print(f"a monitor paused for 3 s under a flood: {brakes} brake lines, {cruises} cruise lines")
    assert all(0 < x <= LIMIT_MS for ms in got.values() for x in ms), got
    assert max(got["overseer"]) < 100, got  # its token goes at once: no need to wait out the watchdog
    assert brakes == 0 and cruises >= 10, (brakes, cruises)
    assert "is gone and no other is on the bus" in log and "no heartbeat for" in log
