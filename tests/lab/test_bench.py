"""`lfi bench`'s options come from `BenchSettings`: the parts as an enum list, a file under the flags."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import services.lab.proofs.bench
from cli_helpers import assert_help_documents, capture, invoke
from services.lab.proofs.bench import TRAINING_FLAGS, BenchPart, BenchSettings, cpu_line, cpu_summary, wire_of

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
    assert (default.minutes, default.rounds, default.scenarios, default.out, default.parts) == (0.5, 3, ["highway", "racetrack"], None, list(BenchPart))
    assert len(default.parts) == 10 and (default.device, default.seconds, default.threads) == ("cpu", 10.0, 2)
    assert (default.async_s, default.publish_every, default.publish_interval_s) == (120.0, None, None)  # async: the learner's own
    assert (mine.minutes, mine.scenarios, mine.out, mine.parts, mine.threads) == (0.5, ["highway"], "b.json", ["ingest", "codec"], 4)


def test_bench_refuses_an_unknown_part(monkeypatch):
    got = capture(monkeypatch, services.lab.proofs.bench, "run_bench")
    result = invoke(["bench", "--only", "codecs"])
    assert result.exit_code == 2
    assert "'env', 'stack', 'weights', 'ingest', 'scaling', 'monitor', 'codec', 'train', 'async', 'rtt'" in " ".join(result.output.split())
    assert got == []


def test_the_codec_part_alone_writes_its_numbers(tmp_path: Path):
    out = tmp_path / "bench.json"
    p = subprocess.run(
        [sys.executable, "-m", "services.cli", "bench", "--only", "codec", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 0, p.stderr[-3000:]
    results = json.loads(out.read_text())
    assert sorted(results) == ["codec/segment", "codec/state", "codec/weights", "cpu"]
    cpu = results.pop("cpu")
    assert cpu["cores"] >= 1 and set(cpu["flags"]) == {"amx_tile", "amx_bf16", "avx512_bf16", "avx512f", "avx2"}
    assert p.stdout.startswith(f"cpu: {cpu['model']}, {cpu['cores']} cores; amx_tile ")
    assert all(r["bytes"] > 0 and r["decode_us"] > 0 and r["encode_us"] > 0 for r in results.values())


CPUINFO = """processor\t: 0
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse2 avx2 avx512f avx512_bf16 amx_bf16 amx_tile
processor\t: 1
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse2 avx2 avx512f avx512_bf16 amx_bf16 amx_tile
"""


def test_the_cpu_line_names_the_model_cores_and_training_flags():
    s = cpu_summary(CPUINFO, 2)
    assert s == {"model": "Intel(R) Xeon(R) Platinum 8480+", "cores": 2, "flags": dict.fromkeys(TRAINING_FLAGS, True)}
    amd = cpu_summary("model name\t: AMD EPYC\nflags\t\t: fpu sse2 avx2 avx512_vnni\n", 2)
    assert amd["flags"] == {"amx_tile": False, "amx_bf16": False, "avx512_bf16": False, "avx512f": False, "avx2": True}
    assert cpu_line(amd) == "cpu: AMD EPYC, 2 cores; amx_tile no, amx_bf16 no, avx512_bf16 no, avx512f no, avx2 yes"
    assert cpu_summary("", None) == {"model": "unknown", "cores": None, "flags": dict.fromkeys(TRAINING_FLAGS, False)}


def test_the_weights_sequence_warms_up_then_alternates_wires_by_round():
    wires = [wire_of(v, 2) for v in range(1 + 3 * 4)]
    assert wires[0] == "float32"  # the warm-up version, left out of the numbers
    assert wires[1:] == ["float32"] * 2 + ["bfloat16"] * 4 + ["float32"] * 4 + ["bfloat16"] * 2
