"""Record payloads of every message kind, and what the codec decodes them into, as fixtures.

The fixtures in ``tests/data/codec_payloads/`` were written by the hand-written codec
of commit 6d16239, before the codec became schema-driven; `tests/common/test_codec_wire.py`
decodes them with the codec of the day and compares the objects with the recorded
ones, so the wire format cannot drift unnoticed. For each case ``<kind>_<n>``:

- ``<kind>_<n>.msgpack``: the payload, as an encoder produced it (or, for the cases made
  by `_hand`, a plain msgpack client following the table of docs/bus.md);
- ``<kind>_<n>.expect.msgpack``: `describe` of what the decoder returned for it.

Rerun only to add cases, and then from the codec the fixtures are meant to pin::

    .venv/bin/python tests/data/make_codec_payloads.py [OUT_DIR]
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
from pathlib import Path

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
OUT = Path(__file__).resolve().parent / "codec_payloads"


def describe(obj):
    """A msgpack-able tree that pins ``obj`` exactly: types, dtypes, shapes, bytes, read-only flags.

    Bytes-like values (bytes, memoryview) are described alike: their content is the
    contract, not which buffer type holds it.
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"$type": type(obj).__name__, "fields": {f.name: describe(getattr(obj, f.name)) for f in dataclasses.fields(obj)}}
    if isinstance(obj, np.ndarray):
        return {"$ndarray": obj.dtype.str, "shape": list(obj.shape), "data": _blob(obj.tobytes()), "writeable": bool(obj.flags.writeable)}
    if isinstance(obj, tuple):
        return {"$tuple": [describe(v) for v in obj]}
    if isinstance(obj, list):
        return [describe(v) for v in obj]
    if isinstance(obj, dict):
        return {"$dict": [[describe(k), describe(v)] for k, v in obj.items()]}
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return {"$bytes": _blob(bytes(obj))}
    if obj is None or type(obj) in (bool, int, float, str):
        return obj
    raise TypeError(f"describe: no description for {type(obj).__name__}")


def _blob(data: bytes):
    """Short bytes as they are; long ones by length and sha256 (the fixtures stay small)."""
    return data if len(data) <= 64 else {"len": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _segment(n: int, stack: int, hw: tuple[int, int], seed: int, mode: str, n_commands: int, actor: str = "car-0", episode: int = 3, first: int = 40):
    from common.segment import Segment

    rng = np.random.default_rng(seed)
    labelled = rng.random(n) < 0.6
    labelled[0] = True
    backtracked = labelled & (rng.random(n) < 0.5) if mode == "lbb" else np.zeros(n, bool)
    # Frames like a road camera's: smooth with noise, not white noise, to be realistic in size.
    base = np.linspace(0, 200, hw[0] * hw[1]).reshape(hw)
    frames = np.stack([base + rng.integers(0, 40, hw) for _ in range(stack - 1 + n)]).astype(np.uint8)
    brake = rng.integers(0, 2, n)
    return Segment(
        segment_id=f"{actor}/{episode}/{first}",
        actor_id=actor,
        episode=episode,
        mode=mode,
        stack=stack,
        steps=np.arange(first, first + n, dtype=np.int64),
        frames=frames,
        speed=rng.uniform(0, 30, n).astype(np.float32),
        command=rng.integers(0, n_commands, n).astype(np.int8),
        action=np.stack([rng.uniform(-1, 1, n), brake], axis=1).astype(np.float32),
        label=np.stack([np.clip(rng.normal(0, 0.5, n), -1, 1), brake], axis=1).astype(np.float32),
        labelled=labelled,
        backtracked=backtracked,
        driver=(rng.random(n) < 0.3).astype(np.uint8),
        policy_version=np.where(np.arange(n) < n // 2, 4, 5).astype(np.int64) if mode != "demo" else np.full(n, -1, np.int64),
        sim_time=np.arange(first, first + n) * 0.1,
        distance=np.cumsum(rng.uniform(0, 3, n)),
    )


def _features(command: int, truck: bool = False, **changes):
    from common.driving import Features

    values = {}
    for i, f in enumerate(dataclasses.fields(Features)):
        kind = f.type if isinstance(f.type, str) else f.type.__name__
        values[f.name] = {"int": 7 * i, "float": 0.37 * i - 2.5, "bool": i % 2 == 0}[kind]
    values.update(command=command, step=812 if truck else 95, on_road=True, crashed=False, gap=200.0, ttc=1e9)
    values.update(changes)
    return Features(**values)


def _hand(kind: str, body: dict, single_float: bool = False) -> bytes:
    """A payload as a plain msgpack client writes it (docs/bus.md: a map with "v" and "kind")."""
    return msgpack.packb({"v": 1, "kind": kind, **body}, use_bin_type=True, use_single_float=single_float)


def _array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def _weights_cases(c):
    import torch

    from common.models import ModelSettings, build_model
    from common.weights import fingerprint, to_named_tensors

    torch.manual_seed(0)
    small = build_model(ModelSettings(policy="branched", frame_size=36, feature_dim=16, goal_dim=8, hidden=16))
    odd = {
        "version": 0,
        "tensors": [
            {"name": "scale", "dtype": "float32", "shape": [], "data": np.float32(0.5).tobytes()},
            {"name": "empty", "dtype": "float32", "shape": [0, 3], "data": b""},
            {"name": "steps", "dtype": "int64", "shape": [1], "data": np.array([1234], "<i8").tobytes()},
            {"name": "half", "dtype": "float16", "shape": [2], "data": np.array([1.5, -2], "<f2").tobytes()},
            {"name": "mask", "dtype": "bool", "shape": [3], "data": b"\x01\x00\x01"},
        ],
    }
    return [
        c.encode_weights(to_named_tensors(small, 12), "branched", fingerprint(small)),
        c.encode_weights(odd, "subgoal", "0" * 64),
        c.encode_weights({"version": 2**40, "tensors": []}, "subgoal", "f" * 64),
    ]


def cases() -> dict[str, list[bytes]]:
    """Payloads per kind; order matters (the file names number them)."""
    from common import codec as c
    from common.driving import Verdict

    road_lines = (np.array([[0, 0], [10, 0.5], [20, 2]], np.float32), np.array([[-5, 3.25], [-5, -3.25]], np.float32))
    return {
        "state": [
            c.encode_state("car-0", 3, _features(0), {"subgoal_distance": 0.75}, policy_version=5, driver=0),
            c.encode_state("truck-0", 0, _features(3, truck=True), {}, policy_version=-1, driver=1),
            c.encode_state(
                "car-1",
                2**31,
                _features(2, crashed=True, on_road=False),
                {"demonstrate": 1, "note": "lane change", "flag": True, "d": np.float32(0.1)},
                policy_version=2**40,
                driver=1,
            ),
            c.encode_state("wagen-ü", 1, _features(np.int64(1), speed=np.float64(12.5), step=np.int64(9)), None, policy_version=0, driver=0),
            _hand(
                "state",
                {"actor_id": "car-2", "episode": 4, "features": {**_features(1).to_dict(), "speed": 12}, "policy_version": 3, "driver": 0},
                single_float=True,
            ),
        ],
        "verdict": [
            c.encode_verdict("car-0", Verdict(episode=3, step=17, takeover=True, danger=True, action=np.array([-0.3, 1.0], np.float32))),
            c.encode_verdict("car-0", Verdict(episode=3, step=18, takeover=False, danger=False)),
            c.encode_verdict("truck-0", Verdict(episode=0, step=2**33, takeover=False, danger=True)),
            c.encode_verdict("car-1", Verdict(episode=1, step=5, takeover=True, danger=False, action=np.array([1.0, 0.0], np.float32))),
            _hand("verdict", {"actor_id": "car-1", "episode": 1, "step": 6, "takeover": True, "danger": True, "action": [-1, 0]}),
        ],
        "segment": [
            c.encode_segment(_segment(20, 4, (84, 84), seed=0, mode="lbb", n_commands=3)),
            c.encode_segment(_segment(12, 1, (8, 6), seed=1, mode="demo", n_commands=3, episode=0, first=0)),
            c.encode_segment(_segment(9, 4, (10, 12), seed=2, mode="col", n_commands=4, actor="truck-0", episode=7, first=300)),
            c.encode_segment(_segment(1, 2, (3, 3), seed=3, mode="lbb", n_commands=3, first=2**35)),
        ],
        "ack": [
            c.encode_ack("car-0/3/40", stored=True, duplicate=False),
            c.encode_ack("car-0/3/40", stored=False, duplicate=True),
            c.encode_ack("car-0/3/41", stored=False, duplicate=False, reason="segment steps are not consecutive"),
            _hand("ack", {"segment_id": "truck-0/7/300", "stored": True, "duplicate": False}),
        ],
        "weights": _weights_cases(c),
        "schedule": [
            c.encode_schedule(c.ScheduleMessage(0, "demonstrate", -1, 3.0, "demo", 5, 5, 5, 100)),
            c.encode_schedule(c.ScheduleMessage(2, "drive", 2, 1.5, "lbb", 5, 5, 5, 100, continuous=False)),
            c.encode_schedule(c.ScheduleMessage(7, "drive", 6, 0.25, "col", 0, 0, 0, 1, continuous=True)),
            c.encode_schedule(c.ScheduleMessage(9, "done", 8, 0.0, "lbb", 10, 3, 4, 10_000)),
            _hand(
                "schedule",
                {
                    "iteration": 1,
                    "phase": "drive",
                    "version": 1,
                    "minutes": 2,
                    "collect": "lbb",
                    "k": 5,
                    "m": 5,
                    "m_post": 5,
                    "demo_segment_steps": 100,
                    "continuous": False,
                },
            ),
        ],
        "report": [
            c.encode_report(c.ReportMessage("car-1", 2, "drive", 7, {"takeovers": 3, "distance": 120.5, "kept/lbb": 40, "failures": np.int64(0)})),
            c.encode_report(c.ReportMessage("car-0", 0, "demonstrate", 0, {})),
            _hand("report", {"actor_id": "truck-0", "iteration": 1, "phase": "drive", "segments": 1, "metrics": {"flag": True, "x": -1.25}}),
        ],
        "camera": [
            c.encode_camera(c.CameraMessage("car-0", 3, 12, 2.4, 1, "left", 1, np.arange(84 * 84, dtype=np.uint32).astype(np.uint8).reshape(84, 84))),
            c.encode_camera(c.CameraMessage("truck-0", 0, 0, 0.0, 3, "cross", 0, np.zeros((0, 0), np.uint8))),
            c.encode_camera(c.CameraMessage("car-1", 1, 99, 9.9, np.int64(0), "", 0, np.full((3, 5), 7, np.uint8))),
        ],
        "road": [
            c.encode_road(c.RoadMessage("car-0", "racetrack", road_lines)),
            c.encode_road(c.RoadMessage("truck-0", "footpath", ())),
            c.encode_road(c.RoadMessage("car-1", "highway", [np.array([[0, 0], [1, 1]], np.float64)])),
        ],
        "estop": [
            c.encode_estop(c.EstopMessage("truck-0")),
            c.encode_estop(c.EstopMessage("car-0", reason="")),
            c.encode_estop(c.EstopMessage("truck-1", reason="pedestrian on the path — stopped by hand")),
        ],
        "summary": [
            c.encode_summary(c.SummaryMessage("car-0/3/12", "car-0", 3, "lbb", 12, 30, 15, 4, 5, 2, 900)),
            c.encode_summary(c.SummaryMessage("car-0/0/0", "car-0", 0, "demo", 0, 0, 1, 1, 0, -1, 1)),
        ],
        "metrics": [
            c.encode_metrics("learner", "0", {"losses/total": 0.25, "perf/steps": np.int64(800), "charts/mode": "lbb", "flag": True, "lr": np.float32(3e-4)}),
            c.encode_metrics("actor", "car-0", {}),
            c.encode_metrics("monitor", "m", {"big": 2**62, "neg": -(2**63), "tiny": 5e-324}),
        ],
    }


def write(out: Path = OUT) -> int:
    from common import codec as c

    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for kind, payloads in cases().items():
        decode = getattr(c, f"decode_{kind}")
        for i, payload in enumerate(payloads):
            (out / f"{kind}_{i}.msgpack").write_bytes(payload)
            (out / f"{kind}_{i}.expect.msgpack").write_bytes(msgpack.packb(describe(decode(payload)), use_bin_type=True))
            n += 1
    return n


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else OUT
    print(f"wrote {write(target)} cases to {target}")
