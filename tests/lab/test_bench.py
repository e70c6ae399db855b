"""`lfi bench`'s options come from `BenchSettings`: the parts as an enum list, a file under the flags."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import services.lab.proofs.bench
from cli_helpers import assert_help_documents, capture, invoke
from services.lab.proofs.bench import BenchPart, BenchSettings

ROOT = Path(__file__).resolve().parents[2]


def test_bench_help_documents_every_option():
    assert_help_documents(["bench", "--help"], BenchSettings)


def test_bench_defaults_then_a_file_then_flags(tmp_path: Path, monkeypatch):
    got = capture(monkeypatch, services.lab.proofs.bench, "run_bench")
    assert invoke(["bench"]).exit_code == 0
    config = tmp_path / "bench.toml"
    config.write_text('minutes = 0.5\nparts = ["codec"]\nscenarios = ["highway"]\nthreads = 4\n')
    assert invoke(["bench", "--config", str(config), "--only", "ingest", "--only", "codec", "--out", "b.json"]).exit_code == 0
    default, mine = got
    assert (default.minutes, default.scenarios, default.out, default.parts) == (1.0, ["highway", "racetrack"], None, list(BenchPart))
    assert len(default.parts) == 9 and (default.device, default.seconds, default.threads) == ("cpu", 10.0, 2)
    assert (default.async_s, default.publish_every, default.publish_interval_s) == (120.0, None, None)  # async: the learner's own
    assert (mine.minutes, mine.scenarios, mine.out, mine.parts, mine.threads) == (0.5, ["highway"], "b.json", ["ingest", "codec"], 4)


def test_bench_refuses_an_unknown_part(monkeypatch):
    got = capture(monkeypatch, services.lab.proofs.bench, "run_bench")
    result = invoke(["bench", "--only", "codecs"])
    assert result.exit_code == 2
    assert "'env', 'stack', 'weights', 'ingest', 'scaling', 'monitor', 'codec', 'train', 'async'" in " ".join(result.output.split())
    assert got == []


def test_the_codec_part_alone_writes_its_numbers(tmp_path: Path):
    out = tmp_path / "bench.json"
    p = subprocess.run(
        [sys.executable, "-m", "services.cli", "bench", "--only", "codec", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 0, p.stderr[-3000:]
    results = json.loads(out.read_text())
    assert sorted(results) == ["codec/segment", "codec/state", "codec/weights"]
    assert all(r["bytes"] > 0 and r["decode_us"] > 0 and r["encode_us"] > 0 for r in results.values())
