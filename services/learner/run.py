"""A run as the learner keeps it: the files of ``runs/<run>/``: ``config.toml`` (the
resolved settings, `common.settings.dump` of services/learner/settings.py's trees) and
``metrics.jsonl`` (one line per iteration, about one policy version), with the table
printed at the end.

`lfi learner` (services/learner/service.py) and the one-process `lfi experiment`
(services/lab/experiments/experiment.py) write the same files through these functions::

    s = ExperimentSettings(run="demo", iterations=3).resolved()
    dump(s, s.run_dir / CONFIG_NAME)
    append_metrics(s.run_dir / "metrics.jsonl", iteration_line(...))
    print(format_summary(read_metrics(s.run_dir / "metrics.jsonl")))
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from common.durable import disk_full_at, write_all
from common.metrics import RolloutMetrics
from services.learner.device import precision_name
from services.learner.learner import Learner

log = logging.getLogger(__name__)


def iteration_line(
    iteration: int, version: int, metrics: RolloutMetrics, frames_added: int, segments_added: int, expert_frames: int, learner: Learner, drive_s: float
) -> dict:
    """One line of metrics.jsonl: version `version`'s training round and its drive (every actor's, merged);
    `expert_frames`: the labels of its segments that took the expert (`sample_classes.expert_labels`)."""
    terms = learner.last_terms  # the training round that made this version
    return {
        "iteration": iteration,
        "policy_version": version,
        **{k: v for k, v in metrics.to_dict().items() if k != "kept"},
        "frames_added": frames_added,
        "segments_added": segments_added,
        "expert_frames": expert_frames,
        "dataset_segments": len(learner.store),
        "dataset_frames": store_frames(learner),
        "losses": {k: v for k, v in terms.items() if k not in ("d_plus", "d_minus", "samples_per_s", "train_s")},
        "d_plus": terms.get("d_plus"),
        "d_minus": terms.get("d_minus"),
        "samples_per_s": terms.get("samples_per_s"),
        "train_s": terms.get("train_s"),
        "train_steps": learner.gradient_steps,
        "drive_s": drive_s,
        **trained_in(learner),
    }


def trained_in(learner: Learner) -> dict:
    """What the training's numbers depend on besides the settings file: where it trained,
    in which precision, with how many torch threads (docs/reproducibility.md)."""
    return {"device": learner.device.type, "precision": precision_name(learner.dtype), "threads": learner.settings.threads, "seed": learner.settings.seed}


def store_frames(learner: Learner) -> int:
    return learner.store.n_labelled()


def read_metrics(path: Path) -> list[dict]:
    """The complete lines of metrics.jsonl; a torn last line (a crash mid-write) is dropped."""
    if not path.exists():
        return []
    lines = []
    for raw in path.read_text().splitlines():
        try:
            lines.append(json.loads(raw))
        except json.JSONDecodeError:
            log.warning("%s: dropping a torn line", path)
            break
    return lines


def append_metrics(path: Path, line: dict) -> None:
    """Append one line, fsynced; `common.durable.DiskFull` if there is no room, and then nothing of it stays
    (a part of it would end the file's readable lines there, see `read_metrics`)."""
    data = (json.dumps(line) + "\n").encode()
    with disk_full_at(path):
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC, 0o644)
        try:
            end = os.fstat(fd).st_size
            try:
                write_all(fd, data)
                os.fsync(fd)
            except BaseException:
                os.ftruncate(fd, end)
                raise
        finally:
            os.close(fd)


def format_summary(lines: list[dict]) -> str:
    """The per-iteration table printed at the end of a run; with a test bank (the lines' ``bank_*``
    fields), the version's distance without intervention and interventions per km on it beside its drive's."""
    bank = any("bank_episodes" in line for line in lines)
    cols = ["iter", "version", "dist w/o int. m", "time w/o int. s", "takeovers"]
    cols += ["bank dist m", "bank /km"] if bank else []
    cols += ["frames added", "data set", "loss", "train s", "drive s"]
    out = [" | ".join(cols)]
    for line in lines:
        loss = line["losses"].get("loss")
        values = [
            str(line["iteration"]),
            str(line["policy_version"]),
            f"{line['distance_without_intervention']:.1f}",
            f"{line['time_without_intervention']:.1f}",
            str(line["takeovers"]),
        ]
        if bank:
            per_km = line.get("bank_interventions_per_km")
            values += [
                "-" if "bank_episodes" not in line else f"{line['bank_distance_without_intervention']:.1f}",
                "-" if per_km is None else f"{per_km:.2f}",
            ]
        values += [
            str(line["frames_added"]),
            str(line["dataset_frames"]),
            "-" if loss is None else f"{loss:.4f}",
            "-" if line.get("train_s") is None else f"{line['train_s']:.0f}",
            f"{line['drive_s']:.0f}",
        ]
        out.append(" | ".join(v.rjust(len(c)) for v, c in zip(values, cols)))
    if lines and "precision" in lines[-1]:
        out.append(trained_line(lines[-1]))
    return "\n".join(out)


def trained_line(line: dict) -> str:
    """The line under the table: what a run needs, besides the same settings, to repeat its columns but the timings."""
    return f"trained on {line['device']} in {line['precision']}, {torch_threads(line['threads'])}, seed {line['seed']}"


def torch_threads(n: int) -> str:
    return f"{n} torch thread" if n == 1 else f"{n} torch threads"
