"""What is damaged in a run's store, and accepting a loss: `lfi dataset check RUN` and `lfi dataset repair RUN`.

`check_run(run_dir)` reads ``<run_dir>/dataset`` through `SegmentStore` opened
read-only (nothing is written and no lock taken: a learner may be running) and
verifies ``<run_dir>/checkpoints`` (`services.learner.checkpoints.verify_checkpoints`).
Its `CheckReport` holds one line per finding: ``damage`` (a record of an
acknowledged segment that is unreadable, with the segment ids the index gives it; a
record that passes its checksum and does not decode; a damaged or contradicted
index; a damaged checkpoint or a broken ``latest.pt``) and ``notes`` (the counts, a
torn tail the learner cuts at its next start, a loss accepted earlier). The command
exits non-zero when there is damage. `repair_run` opens the store for writing with
``accept_loss=True``: each damaged stretch is recorded in the index as lost (its bytes
stay in place) and the learner starts without them; it needs the learner stopped::

    report = check_run(Path("runs/r1"))
    if report.damage:
        lost = repair_run(Path("runs/r1"))            # the Damage accepted now
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from services.learner.checkpoints import verify_checkpoints
from services.learner.dataset import DatasetError, SegmentStore
from services.learner.records import Damage

log = logging.getLogger(__name__)


@dataclass
class CheckReport:
    """What `check_run` found: damage (the command fails) and notes (it does not)."""

    damage: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    segments: int = 0
    lost: list[str] = field(default_factory=list)
    """Ids of acknowledged segments that are unreadable and not yet accepted as lost."""


def check_run(run_dir: Path) -> CheckReport:
    """Verify a run's data set and checkpoints; DatasetError if there is no data set."""
    report = CheckReport()
    dataset = run_dir / "dataset"
    with SegmentStore(dataset, read_only=True) as store:
        size = store.log_path.stat().st_size
        report.segments = len(store)
        report.notes.append(
            f"{dataset}: {len(store)} segments, {store.n_steps()} steps ({store.n_labelled()} labelled), {size / 2**20:.1f} MiB"
            + ("" if store.index_path.exists() else "; no index yet (a store from before it: the learner writes one at its next start)")
        )
        for d in store.damage:
            (report.notes if d.accepted else report.damage).append(f"{store.log_path}: {d.describe()}")
            report.lost += [] if d.accepted else d.ids
        report.damage += [f"{store.log_path}: {line}" for line in store.undecodable]
        report.notes += [f"{store.log_path}: {line}" for line in store.accepted_earlier + ([store.torn_tail] if store.torn_tail else [])]
        if store.index_torn:
            report.notes.append(f"{store.index_path}: {store.index_torn} (the learner cuts it at its next start)")
        for line in store.index_problems:
            report.damage.append(f"{store.index_path}: {line} (the learner rebuilds the index from the log at its next start)")
    checkpoints = run_dir / "checkpoints"
    if checkpoints.is_dir():
        damage, notes = verify_checkpoints(checkpoints)
        report.damage += damage
        report.notes += notes
    else:
        report.notes.append(f"{checkpoints}: none yet")
    return report


def repair_run(run_dir: Path) -> list[Damage]:
    """Record every unaccepted damage of the run's data set as lost; returns it (empty: nothing to repair).

    DatasetError if the store is open elsewhere (a learner is running) or holds a record that does not decode."""
    dataset = run_dir / "dataset"
    if not (dataset / "segments.log").is_file():
        raise DatasetError(f"{dataset / 'segments.log'} does not exist: no data set there")
    with SegmentStore(dataset, accept_loss=True) as store:
        return [d for d in store.damage if not d.accepted]  # as found: accepted from now on
