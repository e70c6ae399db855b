"""`lfi export`: a real run's data set as LeRobotDataset v3.0 and as plain Parquet, read
back with pyarrow and checked value for value against the store; damaged records
reported and counted, never silently dropped."""

import io
import json
import zlib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image
from typer.testing import CliRunner

from common.bank import TestBank
from common.driving import COMMAND_NAMES, DRIVER_EXPERT
from common.world import WorldSettings
from factories import make_segment, record_offsets
from services.cli import app
from services.lab.experiments.experiment import run_experiment
from services.learner.dataset import HEADER, LOG_NAME, MAGIC, SegmentStore
from services.learner.export import STEP_FEATURES, ExportError, export_run
from services.learner.learner import LearnerSettings
from services.learner.settings import ExperimentSettings

FPS = 5  # the racetrack's policy_hz
ARROW_DTYPES = {pa.float32(): "float32", pa.float64(): "float64", pa.int64(): "int64", pa.bool_(): "bool"}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A real run: 15 s of noisy demonstrations and 15 s of LbB on the racetrack (~20 s)."""
    root = tmp_path_factory.mktemp("runs")
    run_experiment(
        ExperimentSettings(
            run="tiny",
            runs_dir=str(root),
            policy="subgoal",
            collect="lbb",
            k=3,
            iterations=2,
            minutes_per_iteration=0.25,
            bc_minutes=0.25,
            seed=5,
            world=WorldSettings(scenario="racetrack"),
            learner=LearnerSettings(bc_steps=4, steps_per_iteration=3, batch_size=8, threads=1),
            bank=TestBank(episodes=0),
        )
    )
    return root / "tiny"


@pytest.fixture(scope="module")
def stored(run_dir):
    with SegmentStore(run_dir / "dataset", read_only=True) as store:
        return list(store.segments()), store.n_labelled()


def decode_png(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)))


def column(table, name) -> np.ndarray:
    return np.asarray(table.column(name).to_pylist())


def expected_columns(seg, episode_index, first):
    n = len(seg)
    return {
        "observation.state": seg.speed[:, None],
        "action": seg.action,
        "complementary_info.is_intervention": (seg.driver == DRIVER_EXPERT).astype(np.float32),
        "command": seg.command,
        "driver": seg.driver,
        "label": seg.label,
        "labelled": seg.labelled,
        "backtracked": seg.backtracked,
        "sample_class": expected_classes(seg),
        "policy_version": seg.policy_version,
        "episode_step": seg.steps,
        "sim_time": seg.sim_time,
        "distance": seg.distance,
        "timestamp": (np.arange(n) / FPS).astype(np.float32),
        "frame_index": np.arange(n),
        "episode_index": np.full(n, episode_index),
        "index": first + np.arange(n),
        "task_index": seg.command,
    }


def expected_classes(seg):
    """The run's two modes, by hand: iteration 0's demonstrations (0), and LbB's intervention (1), backtracked (3) and post-intervention (4) steps."""
    if seg.mode == "demo":
        assert (seg.driver == DRIVER_EXPERT).all()
        return np.where(seg.labelled, 0, -1)
    assert seg.mode == "lbb"
    return np.where(~seg.labelled, -1, np.where(seg.backtracked, 3, np.where(seg.driver == DRIVER_EXPERT, 1, 4)))


def check_steps(table, segments, frames_of):
    """Every step of every segment, in store order, exactly (frames included)."""
    assert table.num_rows == sum(len(s) for s in segments)
    first = 0
    for episode_index, seg in enumerate(segments):
        rows = table.slice(first, len(seg))
        for name, want in expected_columns(seg, episode_index, first).items():
            got = column(rows, name)
            assert got.reshape(want.shape).tolist() == want.tolist(), (seg.segment_id, name)
        frames = frames_of(rows)
        assert frames.dtype == np.uint8 and np.array_equal(frames, seg.frames[seg.stack - 1 :]), seg.segment_id
        first += len(seg)


def test_lerobot_export_holds_every_step_of_a_real_run(run_dir, stored, tmp_path):
    segments, n_labelled = stored
    out = tmp_path / "lerobot"
    report = export_run(run_dir, out, "lerobot")
    assert (report.episodes, report.steps, report.labelled, report.fps, report.problems) == (len(segments), sum(map(len, segments)), n_labelled, FPS, [])
    assert {s.mode for s in segments} == {"demo", "lbb"} and any(s.backtracked.any() for s in segments)
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    check_steps(data, segments, lambda rows: np.stack([decode_png(x["bytes"]) for x in rows.column("observation.images.front").to_pylist()]))
    assert int(column(data, "labelled").sum()) == n_labelled
    # info.json describes exactly the columns there are, with their types and shapes
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS and info["robot_type"] == "highway"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (len(segments), data.num_rows, 3)
    assert set(info["features"]) == set(data.column_names)
    classes = info["lfi/sample_classes"]
    assert classes["names"][:2] == ["demonstration", "intervention"] and classes["unlabelled"] == -1
    assert sum(classes["counts"].values()) == n_labelled and classes["counts"]["backtracked"] == int(sum(s.backtracked.sum() for s in segments))
    assert classes["weights"]["uniform"]["demonstration"] == 1.0 and set(classes["weights"]) == {"uniform", "iwr", "sirius"}
    image = info["features"]["observation.images.front"]
    assert image == {"dtype": "image", "shape": [84, 84, 1], "names": ["height", "width", "channels"]}
    for name, ft in info["features"].items():
        if name == "observation.images.front":
            continue
        arrow = data.schema.field(name).type
        width = getattr(arrow, "list_size", 1)
        assert ([width], ARROW_DTYPES[arrow.value_type if width > 1 else arrow]) == (ft["shape"], ft["dtype"]), name
    check_episodes(out, segments)


def check_episodes(out, segments):
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    first = 0
    for i, (row, seg) in enumerate(zip(episodes, segments, strict=True)):
        assert (row["episode_index"], row["length"], row["dataset_from_index"], row["dataset_to_index"]) == (i, len(seg), first, first + len(seg))
        assert (row["data/chunk_index"], row["data/file_index"]) == (0, 0)
        assert row["tasks"] == [COMMAND_NAMES[c] for c in sorted(set(seg.command.tolist()))]
        assert (row["lfi/segment_id"], row["lfi/actor_id"], row["lfi/episode"], row["lfi/mode"], row["lfi/stack"], row["lfi/first_step"]) == (
            seg.segment_id,
            seg.actor_id,
            seg.episode,
            seg.mode,
            seg.stack,
            int(seg.steps[0]),
        )
        history = np.stack([decode_png(b) for b in row["lfi/history_frames"]])
        assert np.array_equal(history, seg.frames[: seg.stack - 1])
        first += len(seg)
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.to_pydict() == {"task_index": [0, 1, 2], "task": list(COMMAND_NAMES)}
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]


def test_lerobot_stats_are_those_of_the_exported_steps(run_dir, stored, tmp_path):
    segments, _ = stored
    export_run(run_dir, tmp_path / "lerobot", "lerobot")
    stats = json.loads((tmp_path / "lerobot/meta/stats.json").read_text())
    assert set(stats) == set(STEP_FEATURES) | {"observation.images.front"}
    speed = np.concatenate([s.speed for s in segments]).astype(np.float64)
    assert stats["observation.state"]["count"] == [speed.size]
    assert stats["observation.state"]["mean"] == pytest.approx([speed.mean()]) and stats["observation.state"]["max"] == pytest.approx([speed.max()])
    assert stats["observation.state"]["q50"] == pytest.approx([np.median(speed)])
    steer = np.concatenate([s.action[:, 0] for s in segments])
    assert stats["action"]["min"][0] == pytest.approx(steer.min()) and len(stats["action"]["std"]) == 2
    pixels = np.concatenate([s.frames[s.stack - 1 :].ravel() for s in segments]) / 255.0
    image = {k: np.asarray(v) for k, v in stats["observation.images.front"].items()}
    assert image["mean"].shape == (1, 1, 1) and image["mean"].item() == pytest.approx(pixels.mean())
    assert image["std"].item() == pytest.approx(pixels.std()) and image["q50"].item() == pytest.approx(np.quantile(pixels, 0.5, method="inverted_cdf"))
    assert stats["observation.images.front"]["count"] == [sum(map(len, segments))]


def test_parquet_export_holds_every_step_with_raw_pixels(run_dir, stored, tmp_path):
    segments, n_labelled = stored
    report = export_run(run_dir, tmp_path / "flat", "parquet")
    assert report.labelled == n_labelled and report.problems == []
    steps = pq.read_table(tmp_path / "flat/steps.parquet")
    meta = json.loads(steps.schema.metadata[b"lfi"])
    assert meta["frame_shape"] == [84, 84] and meta["fps"] == FPS and meta["commands"] == list(COMMAND_NAMES)
    check_steps(steps, segments, lambda rows: rows.column("observation.images.front").combine_chunks().flatten().to_numpy().reshape(-1, 84, 84))
    assert set(meta["features"]) == set(steps.column_names)
    seg_rows = pq.read_table(tmp_path / "flat/segments.parquet").to_pylist()
    assert [r["lfi/segment_id"] for r in seg_rows] == [s.segment_id for s in segments]
    assert all(
        np.array_equal(np.frombuffer(b"".join(r["lfi/history_frames"]), np.uint8).reshape(-1, 84, 84), s.frames[: s.stack - 1])
        for r, s in zip(seg_rows, segments)
    )


def damaged_store(path, n=6):
    """n factory segments; then record 1's payload flipped, record 3 replaced by a record
    whose checksum holds but which does not decode, and a torn half record at the end."""
    with SegmentStore(path) as store:
        for i in range(n):
            store.add(make_segment(i, n=8))
    log = path / LOG_NAME
    offsets = record_offsets(log)
    data = bytearray(log.read_bytes())
    data[offsets[1] + HEADER.size + 5] ^= 0xFF
    junk = b"\x81\xa1v\x01" + bytes(offsets[4] - offsets[3] - HEADER.size - 4)  # a msgpack map, not a segment
    data[offsets[3] : offsets[4]] = HEADER.pack(MAGIC, len(junk), zlib.crc32(junk)) + junk
    data += data[offsets[5] : offsets[5] + 40]
    log.write_bytes(bytes(data))
    return offsets


def test_damaged_records_are_reported_counted_and_left_in_place(tmp_path):
    run = tmp_path / "runs" / "r"
    offsets = damaged_store(run / "dataset")
    before = (run / "dataset" / LOG_NAME).read_bytes()
    report = export_run(run, tmp_path / "out", "parquet", fps=4)
    assert report.episodes == 4 and report.steps == 32 and len(report.problems) == 3
    assert f"damaged record at offset {offsets[1]}" in report.problems[0]
    assert f"record at offset {offsets[3]} passes its checksum but does not decode" in report.problems[1]
    assert f"torn tail at offset {offsets[6]}" in report.problems[2] and "left in place" in report.problems[2]
    assert (run / "dataset" / LOG_NAME).read_bytes() == before  # reading destroyed nothing
    ids = pq.read_table(tmp_path / "out/segments.parquet").column("lfi/segment_id").to_pylist()
    assert ids == [make_segment(i).segment_id for i in (0, 2, 4, 5)]


def test_a_segment_of_another_frame_size_is_reported_not_mixed_in(tmp_path):
    with SegmentStore(tmp_path / "r" / "dataset") as store:
        for i in range(3):
            store.add(make_segment(i, n=8, hw=(7, 5) if i == 1 else (6, 5)))
    report = export_run(tmp_path / "r", tmp_path / "o", "lerobot", fps=4)
    assert (report.episodes, report.steps) == (2, 16)
    assert report.problems == [f"segment {make_segment(1).segment_id!r}: frames [7, 5], the export's [6, 5]: skipped"]
    assert json.loads((tmp_path / "o/meta/info.json").read_text())["features"]["observation.images.front"]["shape"] == [6, 5, 1]


def test_cli_exports_prints_and_fails_loudly_on_damage(tmp_path):
    runner = CliRunner()
    runs = tmp_path / "runs"
    with SegmentStore(runs / "ok" / "dataset") as store:  # held open, as a running learner holds it
        for i in range(4):
            store.add(make_segment(i, n=8))
        result = runner.invoke(app, ["export", "ok", "--runs-dir", str(runs), "--fps", "4"])
    assert result.exit_code == 0, result.output
    assert "4 episodes (segments), 32 steps" in result.output and "4 fps" in result.output
    assert (runs / "ok/export/lerobot/meta/info.json").is_file()
    again = runner.invoke(app, ["export", "ok", "--runs-dir", str(runs), "--fps", "4"])
    assert again.exit_code == 2 and "exists; pass --overwrite" in again.output
    damaged_store(runs / "bad" / "dataset")
    bad = runner.invoke(app, ["export", "bad", "--runs-dir", str(runs), "--fps", "4", "--format", "parquet"])
    assert bad.exit_code == 1
    assert bad.output.count("error: ") == 4 and "3 stretches of the store could not be read" in bad.output


def test_export_refuses_what_it_cannot_write(tmp_path):
    with pytest.raises(ExportError, match="unknown format"):
        export_run(tmp_path, tmp_path / "o", "hdf5")
    with pytest.raises(ExportError, match="does not exist"):
        export_run(tmp_path / "nothing", tmp_path / "o", "lerobot")
    with SegmentStore(tmp_path / "r" / "dataset") as store:
        store.add(make_segment(0, n=1))
    with pytest.raises(ExportError, match="pass --fps"):
        export_run(tmp_path / "r", tmp_path / "o", "lerobot")
