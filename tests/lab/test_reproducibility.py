"""docs/reproducibility.md's claim, tested: two `lfi experiment` processes with the same
settings, seed, precision and thread count write the same metrics.jsonl but for the
timings, and the table ends with the line that says what it trained on and in."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent.parent
TIMING = {"drive_s", "train_s", "samples_per_s"}
TINY = ["--scenario", "racetrack", "--iterations", "2", "--minutes-per-iteration", "0.2", "--bc-minutes", "0.2",
        "--bc-steps", "4", "--train-steps", "3", "--batch-size", "8", "--k", "3", "--seed", "5",
        "--threads", "1", "--precision", "fp32", "--device", "cpu", "--bank-episodes", "0"]  # fmt: skip


def experiment(runs_dir: Path, run: str) -> tuple[str, list[dict]]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run(
        [sys.executable, "-m", "services.cli", "experiment", "--runs-dir", str(runs_dir), "--run", run, *TINY],
        cwd=ROOT, capture_output=True, text=True, env=env, timeout=600,
    )  # fmt: skip
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    lines = [json.loads(x) for x in (runs_dir / run / "metrics.jsonl").read_text().splitlines()]
    return p.stdout, lines


def test_two_processes_with_the_same_settings_write_the_same_metrics(tmp_path):
    out_a, a = experiment(tmp_path, "a")
    out_b, b = experiment(tmp_path, "b")
    assert [line["iteration"] for line in a] == [0, 1]
    assert [{k: v for k, v in line.items() if k not in TIMING} for line in a] == [{k: v for k, v in line.items() if k not in TIMING} for line in b]
    assert a[1]["losses"]["loss"] > 0 and a[1]["dataset_frames"] > a[0]["dataset_frames"]  # numbers, not two empty runs
    assert {(line["device"], line["precision"], line["threads"], line["seed"]) for line in a} == {("cpu", "fp32", 1, 5)}
    for out in (out_a, out_b):
        table = out[out.index("iter | version") :].splitlines()
        assert table[3] == "trained on cpu in fp32, 1 torch thread, seed 5", table
    assert [row.split(" | ")[2:7] for row in out_a.splitlines() if row.startswith("   ")] == [
        row.split(" | ")[2:7] for row in out_b.splitlines() if row.startswith("   ")
    ]  # the table's columns but the timings, as printed
