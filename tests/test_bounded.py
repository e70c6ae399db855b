"""Bounded everything, on the bus with real processes: floods and slow subscribers cost the real actors nothing.

- 20,000 valid states under 1,000 made-up actor ids (no liveliness token): a real
  actor's next verdict comes as fast as without them (it waited 12-14 s behind them
  before the overseer's inbox was latest-only per actor with live actors first);
- 10^5 such states: the overseer and the monitor stay within a bounded memory (before:
  386 MB and 1.27 GB and a 313 MB recording), the monitor draws none of them, the
  overseer keeps at most its `max_actors` ids;
- a monitor paused while a flood fills its link: a verdict's put never waits (before,
  a blocking put stalled for seconds) and a healthy subscriber still gets every one.

Timings on a shared machine vary; the bounds are generous, the printed numbers are what to compare.
`tools/fault_figures.py` draws the memory and the truck's brakes.
"""

from __future__ import annotations

import re

from fault_helpers import ROOT, memory_under_flood, publish_stall, verdict_latency_under_flood


def _ms(values: list[float | None]) -> str:
    """Round trips for a message: none (no verdict within the wait) printed as such, not a crash before the assertion."""
    return ", ".join("none" if x is None else f"{x:.1f}" for x in values)


def test_a_real_actors_verdict_does_not_wait_behind_20000_forged_states(tmp_path):
    got = verdict_latency_under_flood(ROOT, tmp_path)
    alone, flooded = got["alone_ms"], got["flooded_ms"]
    print(f"verdict round trip alone: {_ms(alone)} ms; right after 20,000 forged states: {_ms(flooded)} ms")
    assert all(x is not None for x in alone) and all(x is not None for x in flooded), got
    assert max(flooded) < 100.0, got


def test_the_overseer_and_the_monitor_stay_bounded_under_100000_states_from_1000_ids(tmp_path):
    got = memory_under_flood(ROOT, tmp_path)
    rows = got["rows"]
    growth = {name: max(row[name] for _, row in rows) - rows[0][1][name] for name in ("overseer", "monitor")}
    grew = f"overseer {growth['overseer']:.0f} MB, monitor {growth['monitor']:.0f} MB"
    print(f"{100_000} states in {got['flood_s']:.1f} s; memory growth: {grew}; recording {got['rrd_mb']:.2f} MB")
    assert growth["overseer"] < 150 and growth["monitor"] < 150, growth
    assert got["rrd_mb"] < 5, got["rrd_mb"]
    assert got["overseer_kept"] and max(got["overseer_kept"]) <= 256, got["overseer_kept"][-5:]
    report = re.findall(r"actors (\d+) \((\d+) messages of actors without a token\)", got["monitor_log"])
    assert report and report[-1][0] == "0" and int(report[-1][1]) > 50_000, report[-3:]  # drawn none (the rest dropped in its inbox)


def test_a_paused_subscriber_holds_up_no_verdict(tmp_path):
    got = publish_stall(tmp_path)
    safety, blocking = got["safety"], got["blocking"]
    d = sorted(safety["delivered_ms"])
    print(
        f"verdict put with a paused monitor: max {max(safety['put_ms']):.1f} ms (a blocking put: max {max(blocking['put_ms']):.0f} ms); "
        f"delivered to a healthy subscriber: median {d[len(d) // 2]:.1f} ms, max {d[-1]:.1f} ms, lost {safety['lost']}"
    )
    assert max(safety["put_ms"]) < 50 and safety["lost"] == 0 and d[-1] < 300, safety
