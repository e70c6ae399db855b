"""The wire format does not drift: payloads recorded from the hand-written codec of commit
6d16239 (tests/data/make_codec_payloads.py) decode into the very objects that codec made,
re-encode into the very bytes, and a plain msgpack client reads and writes them as the
table of docs/bus.md says."""

import importlib.util
import math
from pathlib import Path

import msgpack
import numpy as np
import pytest

from common import codec
from services.lab.proofs.fuzz import reencode

DATA = Path(__file__).resolve().parents[1] / "data"
PAYLOADS = DATA / "codec_payloads"
_spec = importlib.util.spec_from_file_location("make_codec_payloads", DATA / "make_codec_payloads.py")
recorder = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(recorder)

CASES = sorted(p.name.removesuffix(".msgpack") for p in PAYLOADS.glob("*.msgpack") if not p.name.endswith(".expect.msgpack"))
KINDS = sorted(codec.MAX_MESSAGE_BYTES)


def _decoder(case: str):
    return getattr(codec, f"decode_{case.rsplit('_', 1)[0]}")


def test_every_kind_has_recorded_payloads():
    kinds = {case.rsplit("_", 1)[0] for case in CASES}
    assert kinds == set(KINDS) and len(CASES) >= 40


@pytest.mark.parametrize("case", CASES)
def test_recorded_payload_decodes_into_the_recorded_object(case):
    payload = (PAYLOADS / f"{case}.msgpack").read_bytes()
    expected = msgpack.unpackb((PAYLOADS / f"{case}.expect.msgpack").read_bytes(), raw=False)
    assert recorder.describe(_decoder(case)(payload)) == expected


# Cases written by hand (`_hand` in the recorder) differ from what an encoder writes: a
# missing optional field, an int or a float32 where the encoder writes a float64.
HAND_WRITTEN = {"state_4", "verdict_4", "ack_3", "schedule_4", "report_2"}


# An empty road decodes as one empty line (np.split of no points), as it always did, and a
# line of fewer than 2 points does not encode: that one case has no round trip.
NO_ROUND_TRIP = {"road_1"}


@pytest.mark.parametrize("case", sorted(set(CASES) - NO_ROUND_TRIP))
def test_decoded_objects_encode_into_the_recorded_bytes(case):
    kind = case.rsplit("_", 1)[0]
    payload = (PAYLOADS / f"{case}.msgpack").read_bytes()
    again = reencode(kind, _decoder(case)(payload))
    if case in HAND_WRITTEN:
        assert recorder.describe(_decoder(case)(again)) == recorder.describe(_decoder(case)(payload))
    else:
        assert again == payload


def test_the_recorder_reproduces_the_fixtures_byte_for_byte(tmp_path):
    """Today's encoders, on the recorder's inputs, write exactly what the old codec wrote."""
    recorder.write(tmp_path)
    for case in CASES:
        for suffix in (".msgpack", ".expect.msgpack"):
            assert (tmp_path / f"{case}{suffix}").read_bytes() == (PAYLOADS / f"{case}{suffix}").read_bytes(), case + suffix


# -- a plain client, as docs/bus.md describes it -------------------------------------------------


def _plain_client():
    """The plain client of docs/bus.md (its first python block), run as it is printed there."""
    text = (Path(__file__).resolve().parents[2] / "docs" / "bus.md").read_text()
    start = text.index("```python\n") + len("```python\n")
    code = text[start : text.index("```", start)]
    namespace: dict = {}
    exec(compile(code, "docs/bus.md", "exec"), namespace)
    return namespace["read"]


def test_the_plain_client_of_the_docs_reads_every_kind():
    read = _plain_client()
    for case in CASES:
        msg = read((PAYLOADS / f"{case}.msgpack").read_bytes())
        assert msg["v"] == 1 and msg["kind"] == case.rsplit("_", 1)[0]
    seg = read((PAYLOADS / "segment_0.msgpack").read_bytes())
    expected = codec.decode_segment((PAYLOADS / "segment_0.msgpack").read_bytes())
    assert seg["frames"].shape == (seg["stack"] - 1 + len(seg["steps"]), 84, 84) and seg["frames"].dtype == np.uint8
    assert all(np.array_equal(seg[name], getattr(expected, name)) for name in ("frames", "steps", "speed", "label", "labelled", "sim_time"))
    assert seg["segment_id"] == f"{seg['actor_id']}/{seg['episode']}/{seg['steps'][0]}"
    road = read((PAYLOADS / "road_0.msgpack").read_bytes())
    assert road["points"].shape == (5, 2) and road["lengths"].tolist() == [3, 2]


def test_the_codec_reads_what_a_plain_client_writes():
    """An estop from a plain client (any host on the bus may stop a vehicle), and a verdict."""
    estop = msgpack.packb({"v": 1, "kind": "estop", "actor_id": "truck-0", "reason": "by hand"})
    assert codec.decode_estop(estop) == codec.EstopMessage("truck-0", "by hand")
    verdict = msgpack.packb({"v": 1, "kind": "verdict", "actor_id": "car-0", "episode": 2, "step": 9, "takeover": True, "danger": True, "action": [0.25, 1]})
    actor, v = codec.decode_verdict(verdict)
    assert actor == "car-0" and (v.step, v.takeover) == (9, True) and v.action.tolist() == [0.25, 1.0]
    with pytest.raises(codec.CodecError, match="brake"):
        codec.decode_verdict(msgpack.packb({**msgpack.unpackb(verdict), "action": [0.25, 0.5]}))
    assert math.isclose(codec.decode_state((PAYLOADS / "state_4.msgpack").read_bytes()).features.speed, 12.0)
