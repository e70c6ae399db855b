"""What `lfi up` shows while a run goes: the iteration, the phase, each actor's steps/s and takeovers, the ETA.

Everything comes from the bus, never from log files: `ProgressFeed` subscribes to the
run's ``learner/schedule`` and ``*/*/metrics`` (the actors' phase progress, the
learner's iteration lines, where the monitor's viewer is) and feeds a `RunProgress`,
the pure state, which tells the phase - the schedule's demonstrate and drive, and
train, the gap between a sync phase that every actor has finished and the next one.
On a terminal `RichView` redraws it in place (rich); elsewhere (pipes, CI, tests)
`PlainView` prints one plain line per phase change and never an escape code::

    progress = RunProgress(iterations=4)
    feed = ProgressFeed(session, run, progress)
    view = RichView(progress) if sys.stdout.isatty() else PlainView(progress)
    with view:
        while running:
            feed.poll(); progress.alive = alive_actors; view.update()
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
from dataclasses import dataclass
from typing import TextIO

import zenoh

from common import keys
from common.codec import CodecError, MetricsMessage, ScheduleMessage, decode_metrics, decode_schedule

log = logging.getLogger(__name__)


@dataclass
class ActorProgress:
    """One actor's latest account of its phase (`services/actor/progress.py` publishes it)."""

    iteration: int = -1
    phase: str = ""
    steps: int = 0
    sim_time: float = 0.0
    steps_per_s: float = 0.0
    takeovers: int = 0
    done: bool = False


ITERATION_COLUMNS = ("policy_version", "distance_without_intervention", "time_without_intervention", "takeovers", "frames_added", "dataset_frames")


class RunProgress:
    """The run as the bus tells it; see the module docstring. ``iterations``: the learner's count, if known."""

    def __init__(self, iterations: int | None = None):
        self.iterations = iterations
        self.schedule: ScheduleMessage | None = None
        self.actors: dict[str, ActorProgress] = {}
        self.lines: dict[int, dict] = {}
        """Each iteration's metrics line, rebuilt from what the learner published (``iteration/<name>``)."""
        self.viewer: str | None = None
        self.started: float | None = None
        """When the first phase was scheduled (time.monotonic)."""
        self.ended: float | None = None
        """When the learner said the run is done."""
        self.alive: set[str] | None = None
        """The actors whose liveliness tokens are up, if known: a phase is over when each has finished it."""

    # -- feeding --------------------------------------------------------------------------
    def on_schedule(self, msg: ScheduleMessage, now: float) -> None:
        self.schedule = msg
        if self.started is None:
            self.started = now
        if msg.phase == "done" and self.ended is None:
            self.ended = now

    def on_metrics(self, msg: MetricsMessage) -> None:
        v = msg.values
        if msg.role == "actor" and isinstance(v.get("phase"), str) and isinstance(v.get("iteration"), int):
            self.actors[msg.id] = ActorProgress(
                iteration=v["iteration"], phase=v["phase"], steps=int(v.get("drive/steps", 0)), sim_time=float(v.get("drive/sim_time", 0.0)),
                steps_per_s=float(v.get("drive/steps_per_s", 0.0)), takeovers=int(v.get("drive/takeovers", 0)), done=bool(v.get("drive/done", 0)),
            )  # fmt: skip
        elif msg.role == "learner" and isinstance(v.get("iteration"), int):
            self.lines[v["iteration"]] = iteration_line(v)
        elif msg.role == "monitor":
            web, address = v.get("viewer/web"), v.get("viewer/address")
            self.viewer = web if isinstance(web, str) else f"rerun --connect {address}" if isinstance(address, str) else self.viewer

    # -- reading --------------------------------------------------------------------------
    def in_phase(self) -> list[tuple[str, ActorProgress]]:
        """The actors that have reported on the scheduled phase, by id."""
        s = self.schedule
        if s is None:
            return []
        return sorted((a, p) for a, p in self.actors.items() if (p.iteration, p.phase) == (s.iteration, s.phase))

    @property
    def phase(self) -> tuple[int | None, str]:
        """(iteration, phase): starting, demonstrate, train, drive or done."""
        s = self.schedule
        if s is None:
            return None, "starting"
        if s.phase == "done":
            return None, "done"
        if s.continuous:
            return len(self.lines), "drive"
        actors = self.in_phase()
        finished = bool(actors) and all(p.done for _, p in actors) and (self.alive is None or self.alive <= {a for a, _ in actors})
        if finished and s.phase == "demonstrate":
            return 0, "train"
        if finished and (self.iterations is None or s.iteration + 1 < self.iterations):
            return s.iteration + 1, "train"
        return s.iteration, s.phase

    def done_units(self) -> float:
        """Phases behind us, out of `total_units`: demonstrate, train, drive 0, then train and drive per iteration."""
        iteration, phase = self.phase
        if phase == "starting":
            return 0.0
        if phase == "done":
            return float(self.total_units() or 0)
        if phase == "demonstrate":
            return self._driven()
        if phase == "train":
            return 1.0 + 2 * (iteration or 0)
        if self.schedule is not None and self.schedule.continuous:  # async: by the iteration lines written
            return min(float(self.total_units() or "inf"), 2.0 + 2 * (iteration or 0))
        return 2.0 + 2 * (iteration or 0) + self._driven()

    def total_units(self) -> int | None:
        return None if self.iterations is None else 1 + 2 * self.iterations

    def eta(self, now: float) -> float | None:
        """Seconds left, from the pace so far; None until there is a pace (or without the iteration count)."""
        total, done = self.total_units(), self.done_units()
        if total is None or self.started is None or done < 0.1:
            return None
        return (now - self.started) * max(0.0, total - done) / done

    def _driven(self) -> float:
        """How far through its minutes the scheduled phase is, averaged over the actors driving it (0..1)."""
        s, actors = self.schedule, self.in_phase()
        if s is None or not actors or s.minutes <= 0:
            return 0.0
        return sum(1.0 if p.done else min(1.0, p.sim_time / (60.0 * s.minutes)) for _, p in actors) / len(actors)


def iteration_line(values: dict) -> dict:
    """A metrics.jsonl line (the columns of the summary table) from the learner's ``iteration/<name>`` values."""
    line = {"iteration": values["iteration"], **{c: values.get(f"iteration/{c}") for c in ITERATION_COLUMNS}}
    line["losses"] = {k.removeprefix("iteration/losses/"): v for k, v in values.items() if k.startswith("iteration/losses/")}
    line["train_s"] = values.get("iteration/train_s")
    line["drive_s"] = values.get("iteration/drive_s")
    if "iteration/precision" in values:  # the table's last line: what it trained on and in (services.learner.run.trained_line)
        line.update({name: values.get(f"iteration/{name}") for name in ("device", "precision", "threads", "seed")})
    return line


class ProgressFeed:
    """The run's schedule and metrics from the bus into a `RunProgress` (callbacks only enqueue; `poll` decodes)."""

    def __init__(self, session: zenoh.Session, run: str, progress: RunProgress):
        self.progress, self.refused = progress, 0
        self._schedule = session.declare_subscriber(keys.learner_schedule(run), zenoh.handlers.FifoChannel(64))
        self._metrics = session.declare_subscriber(keys.all_metrics(run), zenoh.handlers.FifoChannel(4096))
        # A learner already running (lfi up --connect) put its schedule before we listened.
        self._asked: zenoh.handlers.Handler | None = session.get(keys.learner_schedule(run), zenoh.handlers.FifoChannel(4), timeout=5.0)

    def poll(self) -> None:
        now = time.monotonic()
        for reply in self._answers():
            if reply.ok is not None and self.progress.schedule is None:
                self._decode(decode_schedule, reply.ok, lambda m: self.progress.on_schedule(m, now))
        while (sample := self._schedule.try_recv()) is not None:
            self._decode(decode_schedule, sample, lambda m: self.progress.on_schedule(m, now))
        while (sample := self._metrics.try_recv()) is not None:
            self._decode(decode_metrics, sample, self.progress.on_metrics)

    def _answers(self) -> list[zenoh.Reply]:
        """The replies to the schedule query that have come; the query is forgotten once it is answered in full."""
        out = []
        while self._asked is not None:
            try:
                reply = self._asked.try_recv()
            except zenoh.ZError:  # closed: every reply is in (or the query timed out)
                self._asked = None
                break
            if reply is None:
                break
            out.append(reply)
        return out

    def _decode(self, decode, sample: zenoh.Sample, apply) -> None:
        try:
            apply(decode(sample.payload.to_bytes()))
        except CodecError as e:
            self.refused += 1
            log.debug("ignored a message on %s: %s", sample.key_expr, e)

    def close(self) -> None:
        for sub in (self._schedule, self._metrics):
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()


# -- the two views ----------------------------------------------------------------------------


def clock(seconds: float | None) -> str:
    """``m:ss`` (or ``h:mm:ss``); ``-`` when unknown."""
    if seconds is None:
        return "-"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def headline(progress: RunProgress, now: float) -> str:
    """``iter 1/3 drive · 0:42 · ETA 2:10``: where the run is."""
    iteration, phase = progress.phase
    last = "" if progress.iterations is None else f"/{progress.iterations - 1}"
    where = phase if iteration is None else f"iter {iteration}{last} {phase}"
    elapsed = None if progress.started is None else (progress.ended or now) - progress.started
    return f"{where} · {clock(elapsed)} · ETA {clock(progress.eta(now))}"


def actor_summary(progress: RunProgress) -> str:
    """``car-0 51.2 steps/s, 2 takeovers; car-1 ...``: each actor's latest phase."""
    return "; ".join(f"{a} {p.steps_per_s:.1f} steps/s, {p.takeovers} takeovers" for a, p in sorted(progress.actors.items()))


class PlainView:
    """One line per phase change (and one for the viewer's address), for pipes and logs."""

    def __init__(self, progress: RunProgress, out: TextIO | None = None):
        self.progress, self.out = progress, out or sys.stdout
        self._phase: tuple | None = None
        self._viewer: str | None = None

    def update(self) -> None:
        p = self.progress
        if p.viewer != self._viewer:
            self._viewer = p.viewer
            print(f"viewer: {p.viewer}", file=self.out, flush=True)
        if p.phase != self._phase and p.phase[1] != "starting":
            self._phase = p.phase
            actors = actor_summary(p)
            print(f"up: {headline(p, time.monotonic())}" + (f" | last phase: {actors}" if actors else ""), file=self.out, flush=True)

    def __enter__(self) -> PlainView:
        return self

    def __exit__(self, *exc) -> None:
        pass


class RichView:
    """The run redrawn in place on a terminal: a headline, the viewer, a table of actors."""

    def __init__(self, progress: RunProgress):
        from rich.console import Console
        from rich.live import Live

        self.progress = progress
        self.live = Live(console=Console(), refresh_per_second=4, transient=False)

    def update(self) -> None:
        self.live.update(self._render(time.monotonic()))

    def _render(self, now: float):
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        p = self.progress
        alive = p.alive or set()
        table = Table(box=None, pad_edge=False)
        for column in ("actor", "phase", "steps", "steps/s", "takeovers", ""):
            table.add_column(column, justify="left" if column in ("actor", "phase", "") else "right")
        for ident in sorted(set(p.actors) | alive):
            a = p.actors.get(ident, ActorProgress())
            phase = f"{a.phase} {a.iteration}" + (" (done)" if a.done else "") if a.phase else "-"
            table.add_row(ident, phase, str(a.steps), f"{a.steps_per_s:.1f}", str(a.takeovers), "" if ident in alive else "[red]gone[/red]")
        parts = [Text(headline(p, now), style="bold")]
        if p.viewer:
            parts.append(Text(f"viewer: {p.viewer}"))
        return Group(*parts, table)

    def __enter__(self) -> RichView:
        self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.live.__exit__(*exc)
