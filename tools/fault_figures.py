"""The figures of the fault measurements, drawn headless with matplotlib into ``docs/``, their numbers printed.

- ``brake``: the truck's brake latency after each fault (the overseer killed, the truck's
  link dropped, the overseer paused), over ``--trials`` trials each, with a real
  truck-backend actor whose servo controller is a pseudo-terminal (tests/fault_helpers.py,
  `BrakeBench`); the limit (300 ms) and the watchdog (250 ms) drawn in.
- ``memory``: the resident memory of an overseer and a monitor while 10^5 valid states
  from 10^3 made-up actor ids arrive (`memory_under_flood`), for this checkout and, with
  ``--baseline TREE``, for another checkout of the project (an older version, say).

Usage (on an idle machine the numbers are the machine's own; on a busy one, compare ratios)::

    python tools/fault_figures.py brake --trials 20          # docs/brake_latency.png
    python tools/fault_figures.py memory --baseline ../old   # docs/flood_memory.png
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "tests"), str(ROOT)]

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fault_helpers import CAUSES, WATCHDOG_S, BrakeBench, memory_under_flood  # noqa: E402

LIMIT_MS = 300.0
NAMES = {"overseer": "overseer killed", "link": "link dropped", "pause": "overseer paused"}


def brake(trials: int, out: Path) -> None:
    with tempfile.TemporaryDirectory() as tmp, BrakeBench(Path(tmp)) as bench:
        got = {cause: [bench.trial(cause) for _ in range(trials)] for cause in CAUSES}
        brakes, cruises = bench.paused_subscriber(3.0)
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for i, cause in enumerate(CAUSES):
        ms = np.asarray(got[cause])
        ax.scatter(ms, np.full(len(ms), i) + np.linspace(-0.15, 0.15, len(ms)), s=14, alpha=0.8)
        p99 = np.percentile(ms, 99)
        print(f"{NAMES[cause]}: {len(ms)} trials, median {np.median(ms):.0f} ms, p99 {p99:.0f} ms, max {ms.max():.0f} ms")
    print(f"a monitor paused for 3 s under a flood: {brakes} brake lines, {cruises} cruise lines")
    ax.axvline(1e3 * WATCHDOG_S, color="grey", linestyle=":", label=f"watchdog {1e3 * WATCHDOG_S:.0f} ms")
    ax.axvline(LIMIT_MS, color="red", linestyle="--", label=f"limit {LIMIT_MS:.0f} ms")
    ax.set_yticks(range(len(CAUSES)), [NAMES[c] for c in CAUSES])
    ax.set_xlabel("brake line on the servo controller after the fault, ms")
    ax.set_xlim(0, LIMIT_MS * 1.15)
    ax.set_title(f"the truck's brake, {trials} trials per fault (a paused monitor: {brakes} brakes)")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"saved {out}")


def memory(baseline: Path | None, states: int, ids: int, out: Path) -> None:
    trees = [("this checkout", ROOT)] + ([("baseline", baseline)] if baseline else [])
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), sharex=True)
    for label, tree in trees:
        with tempfile.TemporaryDirectory() as tmp:
            got = memory_under_flood(tree, Path(tmp), states, ids)
        t = [row[0] for row in got["rows"]]
        for ax, name in zip(axes, ("overseer", "monitor")):
            mb = [row[1][name] for row in got["rows"]]
            ax.plot(t, mb, label=f"{label} (peak {max(mb):.0f} MB)")
            print(f"{label}: {name} {mb[0]:.0f} MB at start, peak {max(mb):.0f} MB, {mb[-1]:.0f} MB at the end")
        print(f"{label}: {states} states in {got['flood_s']:.1f} s; the recording {got['rrd_mb']:.1f} MB")
    for ax, name in zip(axes, ("overseer", "monitor")):
        ax.set_title(f"{name}: resident memory")
        ax.set_xlabel("s (the flood starts at 1 s)")
        ax.set_ylabel("MB")
        ax.legend(fontsize=8)
    fig.suptitle(f"{states:,} valid states from {ids:,} made-up actor ids")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    print(f"saved {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    b = sub.add_parser("brake", help="the truck's brake latency per fault")
    b.add_argument("--trials", type=int, default=10)
    b.add_argument("--out", type=Path, default=ROOT / "docs" / "brake_latency.png")
    m = sub.add_parser("memory", help="overseer and monitor memory under a flood of states")
    m.add_argument("--baseline", type=Path, default=None, help="another checkout of the project to measure beside this one")
    m.add_argument("--states", type=int, default=100_000)
    m.add_argument("--ids", type=int, default=1_000)
    m.add_argument("--out", type=Path, default=ROOT / "docs" / "flood_memory.png")
    args = parser.parse_args()
    if args.what == "brake":
        brake(args.trials, args.out)
    else:
        memory(args.baseline, args.states, args.ids, args.out)


if __name__ == "__main__":
    main()
