"""A run's data set in the formats the field trains with: `lfi export RUN --format lerobot|parquet`.

`export_run` reads ``runs/<run>/dataset`` through `SegmentStore` opened read-only (a
run still going can be exported; nothing of the store changes) and writes one of

* ``lerobot``: a LeRobotDataset v3.0 directory, loadable with
  ``LeRobotDataset(repo_id, root=OUT)``::

      meta/info.json  meta/stats.json  meta/tasks.parquet
      meta/episodes/chunk-000/file-000.parquet
      data/chunk-000/file-000.parquet  (file-001, ... past ~100 MB each)

  Camera frames are PNG images inside the data files (LeRobot's ``image`` feature, what
  it writes with ``use_videos=False``): lossless, so the export holds exactly the pixels
  the learner trains on, which LeRobot's mp4 videos would not, and it needs no encoder.
* ``parquet``: plain Parquet: ``steps.parquet``, one row per step with the same columns
  (frames as raw uint8 pixels, ``H * W`` per row), and ``segments.parquet``, one row per
  segment (the episode table below).

One stored segment is one episode, in the order the store holds them. Per step:
``observation.images.front`` (the newest camera frame, [H, W, 1]), ``observation.state``
([speed m/s]), ``action`` (the executed [steer, brake]), ``complementary_info.is_intervention``
(1.0 where the overseer's expert drove: the flag LeRobot's human-in-the-loop tools
read), ``command`` (c_t), ``driver`` (0 policy, 1 expert), ``label`` (the training
target, meaningful where ``labelled``), ``labelled``, ``backtracked``, ``sample_class`` (where the
label came from, services/learner/sample_classes.py: 0 demonstration, 1 intervention,
2 pre-intervention, 3 backtracked, 4 post-intervention, 5 policy, −1 unlabelled; info.json's
``lfi/sample_classes`` names them and gives each weighting preset's weight per class, so
another library can re-weight the same data), ``policy_version``,
``episode_step`` (the step number in the actor's episode), ``sim_time`` and ``distance``
(since the actor's episode start), and LeRobot's ``timestamp`` (frame_index / fps),
``frame_index``, ``episode_index``, ``index`` and ``task_index`` (the command; its name
is the task). The ``stack - 1`` frames before a segment's first step (the history of its
first observation) belong to no step; the episode table keeps them in
``lfi/history_frames``, with ``lfi/segment_id``, ``lfi/actor_id``, ``lfi/episode``,
``lfi/mode``, ``lfi/stack`` and ``lfi/first_step``. Records the store cannot read
(damaged, torn, or not decodable), and segments whose frames differ in size from the
first one's, are not exported: each is reported on its own line and counted.
"""

from __future__ import annotations

import io
import json
import logging
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from common.driving import DRIVER_EXPERT
from common.segment import Segment
from common.settings import CONFIG_NAME, load_toml
from services.learner.dataset import DatasetError, SegmentStore
from services.learner.sample_classes import UNLABELLED, classify_all, counts_of, weights_table
from services.learner.weighting import CLASS_NAMES

log = logging.getLogger(__name__)

FORMATS = ("lerobot", "parquet")
CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
"""Files per chunk directory (LeRobot's default)."""
DATA_FILE_MB = 100
"""A data file is closed once its frames pass this size (LeRobot's default)."""
IMAGE_KEY = "observation.images.front"
IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
"""How the `datasets` library (and so LeRobot) stores an ``image`` feature."""
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
"""The quantiles LeRobot's stats carry, as q01 ... q99."""

STEP_FEATURES: dict[str, tuple[str, tuple[int, ...], list[str] | None]] = {
    "observation.state": ("float32", (1,), ["speed"]),
    "action": ("float32", (2,), ["steer", "brake"]),
    "complementary_info.is_intervention": ("float32", (1,), None),
    "command": ("int64", (1,), None),
    "driver": ("int64", (1,), None),
    "label": ("float32", (2,), ["steer", "brake"]),
    "labelled": ("bool", (1,), None),
    "backtracked": ("bool", (1,), None),
    "sample_class": ("int64", (1,), None),
    "policy_version": ("int64", (1,), None),
    "episode_step": ("int64", (1,), None),
    "sim_time": ("float64", (1,), None),
    "distance": ("float64", (1,), None),
    "timestamp": ("float32", (1,), None),
    "frame_index": ("int64", (1,), None),
    "episode_index": ("int64", (1,), None),
    "index": ("int64", (1,), None),
    "task_index": ("int64", (1,), None),
}
"""Every per-step column but the frames: (dtype, shape, names), as info.json lists them."""


class ExportError(RuntimeError):
    """The export cannot be written as asked."""


@dataclass
class ExportReport:
    """What an export wrote, and what of the store it could not."""

    out: Path
    format: str
    episodes: int = 0
    steps: int = 0
    labelled: int = 0
    interventions: int = 0
    fps: int = 0
    problems: list[str] = field(default_factory=list)
    """One line per record of the store that is not in the export, and why."""

    def bytes_written(self) -> int:
        return sum(p.stat().st_size for p in self.out.rglob("*") if p.is_file())


# -- reading the store ----------------------------------------------------------------


def read_store(run_dir: Path) -> tuple[list[Segment], list[str]]:
    """The run's stored segments (store order) and a line per stretch the store skipped.

    Segments whose frames differ in size from the first cannot share one image
    feature: they are skipped too, each with its line."""
    with SegmentStore(run_dir / "dataset", read_only=True) as store:
        segments, problems = list(store.segments()), list(store.problems)
    if not segments:
        return [], problems
    hw = segments[0].frames.shape[1:]
    kept = []
    for seg in segments:
        if seg.frames.shape[1:] != hw:
            problems.append(f"segment {seg.segment_id!r}: frames {list(seg.frames.shape[1:])}, the export's {list(hw)}: skipped")
        else:
            kept.append(seg)
    return kept, problems


def infer_fps(segments: list[Segment]) -> int:
    """The control rate, from the steps' simulated (or, on the truck, wall-clock) times."""
    dts = np.concatenate([np.diff(s.sim_time) for s in segments if len(s) > 1] or [np.empty(0)])
    dts = dts[dts > 0]
    if dts.size == 0:
        raise ExportError("no segment has two steps to measure the control rate from: pass --fps")
    rate = 1.0 / float(np.median(dts))
    fps = round(rate)
    if fps < 1 or abs(rate - fps) > 0.02 * fps:
        raise ExportError(f"the steps are {1 / rate:.4f} s apart ({rate:.3f} Hz), not a whole rate LeRobot's fps can hold: pass --fps")
    return fps


def run_backend(run_dir: Path) -> str | None:
    """The run's backend, from its config.toml (`lfi experiment`'s at the top, `lfi learner`'s
    under [experiment]; None without one)."""
    config = run_dir / CONFIG_NAME
    if not config.is_file():
        return None
    settings = load_toml(config)
    return settings.get("experiment", settings).get("backend")


def command_names(run_dir: Path, segments: list[Segment]) -> tuple[str, ...]:
    """The run's command names (its backend's, from config.toml), one per command code."""
    backend = run_backend(run_dir)
    if backend is not None:
        from common.backends import BACKEND_KINDS

        if backend not in BACKEND_KINDS:
            raise ExportError(f"{run_dir / CONFIG_NAME}: unknown backend {backend!r}")
        return BACKEND_KINDS[backend].commands
    top = max(int(s.command.max()) for s in segments)
    return tuple(f"command {c}" for c in range(top + 1))


# -- one segment as columns ---------------------------------------------------------------


def step_columns(seg: Segment, episode_index: int, first_index: int, fps: int, classes: np.ndarray) -> dict[str, np.ndarray]:
    """The per-step columns of one segment (all of `STEP_FEATURES`), as numpy arrays; `classes`: its steps' sample classes."""
    n = len(seg)
    frame_index = np.arange(n, dtype=np.int64)
    command = seg.command.astype(np.int64)
    return {
        "observation.state": seg.speed[:, None],
        "action": seg.action,
        "complementary_info.is_intervention": (seg.driver == DRIVER_EXPERT).astype(np.float32)[:, None],
        "command": command,
        "driver": seg.driver.astype(np.int64),
        "label": seg.label,
        "labelled": seg.labelled,
        "backtracked": seg.backtracked,
        "sample_class": classes.astype(np.int64),
        "policy_version": seg.policy_version,
        "episode_step": seg.steps,
        "sim_time": seg.sim_time,
        "distance": seg.distance,
        "timestamp": (frame_index / fps).astype(np.float32),
        "frame_index": frame_index,
        "episode_index": np.full(n, episode_index, dtype=np.int64),
        "index": first_index + frame_index,
        "task_index": command,
    }


def step_frames(seg: Segment) -> np.ndarray:
    """The newest frame of each step, uint8 [L, H, W]."""
    return seg.frames[seg.stack - 1 :]


def png(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame, mode="L").save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def _arrow(values: np.ndarray, shape: tuple[int, ...]) -> pa.Array:
    """A column as `datasets` types it: a scalar for shape (1,), a fixed-size list otherwise."""
    if shape == (1,):
        return pa.array(values.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), shape[0])


def _image_column(frames: np.ndarray, encode: str) -> pa.Array:
    if encode == "png":
        return pa.array([{"bytes": png(f), "path": None} for f in frames], type=IMAGE_STRUCT)
    pixels = frames[0].size
    return pa.FixedSizeListArray.from_arrays(pa.array(frames.reshape(-1)), pixels)


def step_table(seg: Segment, columns: dict[str, np.ndarray], encode: str) -> pa.Table:
    """One segment's steps as an Arrow table: the frames (``png`` or ``raw``), then the rest."""
    arrays = {IMAGE_KEY: _image_column(step_frames(seg), encode)}
    arrays.update({k: _arrow(columns[k], STEP_FEATURES[k][1]) for k in STEP_FEATURES})
    return pa.table(arrays)


def episode_row(seg: Segment, episode_index: int, first_index: int, tasks: list[str], encode: str) -> dict:
    """One segment's row of the episode table (LeRobot's columns, then ours under ``lfi/``)."""
    history = seg.frames[: seg.stack - 1]
    return {
        "episode_index": episode_index,
        "tasks": tasks,
        "length": len(seg),
        "dataset_from_index": first_index,
        "dataset_to_index": first_index + len(seg),
        "lfi/segment_id": seg.segment_id,
        "lfi/actor_id": seg.actor_id,
        "lfi/episode": seg.episode,
        "lfi/mode": seg.mode,
        "lfi/stack": seg.stack,
        "lfi/first_step": int(seg.steps[0]),
        "lfi/history_frames": [png(f) if encode == "png" else f.tobytes() for f in history],
    }


def episode_table(rows: list[dict]) -> pa.Table:
    """The episode rows as a table; history frames typed even where every list is empty (stack 1)."""
    table = pa.Table.from_pylist(rows)
    i = table.schema.get_field_index("lfi/history_frames")
    return table.set_column(i, "lfi/history_frames", table.column(i).cast(pa.list_(pa.binary())))


# -- statistics (meta/stats.json) -----------------------------------------------------------


class Stats:
    """LeRobot's per-feature statistics (min, max, mean, std, count, q01 ... q99) over every step.

    Frames are counted in a 256-bin histogram, so their statistics are exact; they are
    reported per channel as (1, 1, 1) arrays in [0, 1], as LeRobot normalises images."""

    def __init__(self):
        self._columns: dict[str, list[np.ndarray]] = {k: [] for k in STEP_FEATURES}
        self._histogram = np.zeros(256, dtype=np.int64)
        self._frames = 0

    def add(self, columns: dict[str, np.ndarray], frames: np.ndarray) -> None:
        for k, v in columns.items():
            self._columns[k].append(v.reshape(len(v), -1).astype(np.float64))
        self._histogram += np.bincount(frames.reshape(-1), minlength=256)
        self._frames += len(frames)

    def result(self) -> dict[str, dict[str, list]]:
        out = {IMAGE_KEY: self._image_stats()}
        for k, parts in self._columns.items():
            v = np.concatenate(parts)
            stats = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0), "count": np.array([len(v)])}
            for q in QUANTILES:
                stats[f"q{round(q * 100):02d}"] = np.quantile(v, q, axis=0)
            out[k] = {name: a.tolist() for name, a in stats.items()}
        return out

    def _image_stats(self) -> dict[str, list]:
        h = self._histogram
        values = np.arange(256) / 255.0
        n = int(h.sum())
        mean = float((h * values).sum() / n)
        std = float(np.sqrt(max((h * values**2).sum() / n - mean**2, 0.0)))
        seen = np.flatnonzero(h)
        cdf = np.cumsum(h) / n
        stats = {"min": values[seen[0]], "max": values[seen[-1]], "mean": mean, "std": std}
        for q in QUANTILES:
            stats[f"q{round(q * 100):02d}"] = values[int(np.searchsorted(cdf, q))]
        out: dict[str, list] = {name: [[[float(v)]]] for name, v in stats.items()}
        out["count"] = [self._frames]
        return out


# -- writing ----------------------------------------------------------------------------------

DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"


class DataFiles:
    """LeRobot's data files: one row group per episode; a new file once one passes
    `DATA_FILE_MB`, a new chunk directory every `CHUNKS_SIZE` files."""

    def __init__(self, root: Path):
        self.root, self.chunk, self.file = root, 0, 0
        self._writer: pq.ParquetWriter | None = None
        self._bytes = 0

    def write(self, table: pa.Table) -> tuple[int, int]:
        """Append one episode; the (chunk, file) it went to."""
        if self._writer is not None and self._bytes >= DATA_FILE_MB * 2**20:
            self.close()
            self.chunk, self.file = (self.chunk + 1, 0) if self.file == CHUNKS_SIZE - 1 else (self.chunk, self.file + 1)
        if self._writer is None:
            path = self.root / DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer, self._bytes = pq.ParquetWriter(path, table.schema, compression="snappy"), 0
        self._writer.write_table(table)
        self._bytes += table.nbytes
        return self.chunk, self.file

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def _episodes(segments: list[Segment], classes_of: list[np.ndarray], names: tuple[str, ...], fps: int) -> Iterator[tuple[Segment, int, int, dict, list[str]]]:
    """(segment, episode_index, first global index, its step columns, its tasks) in store order; `classes_of`: each
    segment's sample classes (`classify_all`)."""
    first = 0
    for episode_index, (seg, classes) in enumerate(zip(segments, classes_of)):
        columns = step_columns(seg, episode_index, first, fps, classes)
        tasks = [names[c] for c in sorted(set(columns["command"].tolist()))]
        yield seg, episode_index, first, columns, tasks
        first += len(seg)


def write_lerobot(segments: list[Segment], root: Path, fps: int, names: tuple[str, ...], robot_type: str | None) -> None:
    """The LeRobotDataset v3.0 layout of `segments` under `root` (see the module docstring)."""
    files, stats, rows = DataFiles(root), Stats(), []
    classes_of = classify_all(segments)
    try:
        for seg, episode_index, first, columns, tasks in _episodes(segments, classes_of, names, fps):
            chunk, file = files.write(step_table(seg, columns, "png"))
            stats.add(columns, step_frames(seg))
            row = episode_row(seg, episode_index, first, tasks, "png")
            row.update({"data/chunk_index": chunk, "data/file_index": file, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            rows.append(row)
    finally:
        files.close()
    (root / EPISODES_PATH).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(episode_table(rows), root / EPISODES_PATH, compression="snappy")
    write_tasks(root / "meta" / "tasks.parquet", names)
    hw = segments[0].frames.shape[1:]
    info = lerobot_info(fps, hw, names, robot_type, episodes=len(rows), frames=sum(len(s) for s in segments))
    info["lfi/sample_classes"] = sample_class_info(classes_of)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    (root / "meta" / "stats.json").write_text(json.dumps(stats.result(), indent=4) + "\n")


def lerobot_info(fps: int, hw: tuple[int, int], names: tuple[str, ...], robot_type: str | None, episodes: int, frames: int) -> dict:
    """meta/info.json: LeRobot's `DatasetInfo` fields."""
    features: dict[str, dict] = {IMAGE_KEY: {"dtype": "image", "shape": [*hw, 1], "names": ["height", "width", "channels"]}}
    features.update({k: {"dtype": d, "shape": list(shape), "names": n} for k, (d, shape, n) in STEP_FEATURES.items()})
    return {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": episodes,
        "total_frames": frames,
        "total_tasks": len(names),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{episodes}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": features,
    }


def sample_class_info(classes_of: list[np.ndarray]) -> dict:
    """What the ``sample_class`` column's values mean, and each weighting preset's weight per class on this data."""
    classes = np.concatenate(classes_of)
    return {
        "names": list(CLASS_NAMES),
        "unlabelled": UNLABELLED,
        "counts": dict(zip(CLASS_NAMES, counts_of(classes).tolist())),
        "weights": weights_table(classes),
    }


def write_tasks(path: Path, names: tuple[str, ...]) -> None:
    """meta/tasks.parquet: the task strings as the index of a ``task_index`` column.

    LeRobot reads it with pandas and looks tasks up by that index, so the file carries
    the ``pandas`` schema metadata that makes ``task`` the index (what pandas itself writes)."""
    table = pa.table({"task_index": pa.array(range(len(names)), pa.int64()), "task": pa.array(names, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), path)


def write_parquet(segments: list[Segment], root: Path, fps: int, names: tuple[str, ...]) -> None:
    """steps.parquet (one row group per segment, raw pixels) and segments.parquet."""
    hw = segments[0].frames.shape[1:]
    classes_of = classify_all(segments)
    features = lerobot_info(fps, hw, names, None, 0, 0)["features"]
    lfi = {"frame_shape": list(hw), "fps": fps, "commands": list(names), "features": features, "sample_classes": sample_class_info(classes_of)}
    meta = {"lfi": json.dumps(lfi)}
    writer, rows = None, []
    try:
        for seg, episode_index, first, columns, tasks in _episodes(segments, classes_of, names, fps):
            table = step_table(seg, columns, "raw")
            if writer is None:
                writer = pq.ParquetWriter(root / "steps.parquet", table.schema.with_metadata(meta), compression="snappy")
            writer.write_table(table.replace_schema_metadata(meta))
            rows.append(episode_row(seg, episode_index, first, tasks, "raw"))
    finally:
        if writer is not None:
            writer.close()
    pq.write_table(episode_table(rows).replace_schema_metadata(meta), root / "segments.parquet", compression="snappy")


def export_run(run_dir: str | os.PathLike, out: str | os.PathLike, fmt: str = "lerobot", fps: int | None = None, overwrite: bool = False) -> ExportReport:
    """Export ``run_dir``'s data set to ``out`` in ``fmt``; what was written, and what was not."""
    run_dir, out = Path(run_dir), Path(out)
    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r}; choose one of {FORMATS}")
    if out.exists() and not overwrite:
        raise ExportError(f"{out} exists; pass --overwrite to replace it")
    try:
        segments, problems = read_store(run_dir)
    except DatasetError as e:
        raise ExportError(str(e)) from None
    if not segments:
        raise ExportError(f"{run_dir / 'dataset'} holds no readable segment")
    fps = fps or infer_fps(segments)
    names = command_names(run_dir, segments)
    top = max(int(s.command.max()) for s in segments)
    if top >= len(names):
        raise ExportError(f"a step has command {top}, but the run's backend has {len(names)} commands {names}")
    partial = out.with_name(f".{out.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    if fmt == "lerobot":
        write_lerobot(segments, partial, fps, names, run_backend(run_dir))
    else:
        write_parquet(segments, partial, fps, names)
    if out.exists():
        shutil.rmtree(out)
    os.replace(partial, out)  # a reader never sees half an export
    return ExportReport(
        out=out,
        format=fmt,
        episodes=len(segments),
        steps=sum(len(s) for s in segments),
        labelled=sum(s.n_labelled for s in segments),
        interventions=sum(int((s.driver == DRIVER_EXPERT).sum()) for s in segments),
        fps=fps,
        problems=problems,
    )
