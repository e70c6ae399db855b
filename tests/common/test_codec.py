"""The wire codec: exact round trips, every kind of malformed message refused, and a fuzz loop."""

import dataclasses
import math

import msgpack
import msgspec
import numpy as np
import pytest

from common import codec
from common.codec import (
    MAX_MESSAGE_BYTES,
    SCHEMA_VERSION,
    CodecError,
    decode_ack,
    decode_array,
    decode_metrics,
    decode_segment,
    decode_state,
    decode_verdict,
    encode_ack,
    encode_array,
    encode_metrics,
    encode_segment,
    encode_state,
    encode_verdict,
)
from common.collection import BacktrackSettings
from common.driving import DRIVER_EXPERT, DRIVER_POLICY, Features, Verdict
from common.segment import Segment
from services.actor.backtracker import Backtracker, Step


def make_segment(n=12, stack=3, hw=(7, 5), seed=0, segment_id="car-0/3/40") -> Segment:
    rng = np.random.default_rng(seed)
    labelled = rng.random(n) < 0.6
    labelled[0] = True
    backtracked = labelled & (rng.random(n) < 0.5)
    label = np.stack([rng.uniform(-1, 1, n), rng.integers(0, 2, n)], axis=1).astype(np.float32)
    return Segment(
        segment_id=segment_id,
        actor_id="car-0",
        episode=3,
        mode="lbb",
        stack=stack,
        steps=np.arange(40, 40 + n, dtype=np.int64),
        frames=rng.integers(0, 256, (stack - 1 + n, *hw), dtype=np.uint8),
        speed=rng.uniform(0, 30, n).astype(np.float32),
        command=rng.integers(0, 3, n).astype(np.int8),
        action=np.stack([rng.uniform(-1, 1, n), rng.integers(0, 2, n)], axis=1).astype(np.float32),
        label=label,
        labelled=labelled,
        backtracked=backtracked,
        driver=rng.integers(0, 2, n).astype(np.uint8),
        policy_version=np.full(n, 4, dtype=np.int64),
        sim_time=np.arange(n) * 0.25,
        distance=np.cumsum(rng.uniform(0, 3, n)),
    )


def make_features(**changes) -> Features:
    values = {}
    for i, f in enumerate(dataclasses.fields(Features)):
        kind = f.type if isinstance(f.type, str) else f.type.__name__
        values[f.name] = {"int": i, "float": 0.1 * i - 1.3, "bool": i % 2 == 0}[kind]
    values.update(changes)
    return Features(**values)


def state_bytes(**extra) -> bytes:
    return encode_state("car-0", 2, make_features(), {"subgoal_distance": 0.75, **extra}, policy_version=5, driver=DRIVER_EXPERT)


def verdict_bytes() -> bytes:
    return encode_verdict("car-0", Verdict(episode=2, step=17, takeover=True, danger=True, action=np.array([-0.3, 1.0], np.float32)))


def raw(data: bytes) -> dict:
    return msgpack.unpackb(data, raw=False)


def repack(data: bytes, edit) -> bytes:
    """The message with ``edit(map)`` applied, re-encoded without any checks."""
    obj = raw(data)
    edit(obj)
    return msgpack.packb(obj, use_bin_type=True)


def bitwise_equal(a: Segment, b: Segment) -> bool:
    return all(
        getattr(a, f.name).tobytes() == getattr(b, f.name).tobytes() and getattr(a, f.name).dtype == getattr(b, f.name).dtype
        for f in dataclasses.fields(Segment)
        if isinstance(getattr(a, f.name), np.ndarray)
    )


# -- round trips ------------------------------------------------------------------------


def test_segment_round_trip_is_exact_and_read_only():
    seg = make_segment()
    got = decode_segment(encode_segment(seg))
    assert got.equals(seg) and bitwise_equal(got, seg)
    assert got.observation(4).tobytes() == seg.observation(4).tobytes()
    assert not got.frames.flags.writeable


def test_segment_from_the_backtracker_round_trips():
    out = []
    bt = Backtracker(BacktrackSettings(mode="lbb", m=3, k=2), out.append, actor_id="car")
    bt.add_first(0)
    for t in range(30):
        expert = 10 <= t < 13
        obs = np.stack([np.full((4, 4), max(t - j, 0), np.uint8) for j in (1, 0)])
        a = np.array([-0.5, 1.0] if expert else [0.01 * t, 0.0], np.float32)
        bt.add(Step(t, obs, 9.5, 0, a, DRIVER_EXPERT if expert else DRIVER_POLICY, 7, 0.25 * t, 2.0 * t))
    bt.reset()
    assert len(out) == 1
    assert decode_segment(encode_segment(out[0])).equals(out[0])


def test_state_round_trip_converts_numpy_scalars():
    f = make_features(speed=np.float64(12.5), step=np.int64(9), on_road=np.bool_(True))
    data = encode_state("car-0", 2, f, {"subgoal_distance": np.float32(0.5), "note": "ok", "n": 3}, policy_version=5, driver=DRIVER_EXPERT)
    msg = decode_state(data)
    assert msg.actor_id == "car-0" and msg.episode == 2 and msg.policy_version == 5 and msg.driver == DRIVER_EXPERT
    assert msg.features == make_features(speed=12.5, step=9, on_road=True)
    assert type(msg.features.speed) is float and type(msg.features.step) is int and type(msg.features.on_road) is bool
    assert msg.extra == {"subgoal_distance": 0.5, "note": "ok", "n": 3}
    assert len(data) < 2000


def test_verdict_round_trip_keeps_the_float32_action_bitwise():
    a = np.array([np.float32(-0.3), 1.0], np.float32)
    actor, v = decode_verdict(encode_verdict("car-0", Verdict(episode=2, step=17, takeover=True, danger=False, action=a)))
    assert actor == "car-0" and (v.episode, v.step, v.takeover, v.danger) == (2, 17, True, False)
    assert v.action.dtype == np.float32 and v.action.tobytes() == a.tobytes()
    _, v = decode_verdict(encode_verdict("car-1", Verdict(episode=0, step=0, takeover=False, danger=True)))
    assert v.action is None and v.danger and not v.takeover


def test_ack_and_metrics_round_trip():
    ack = decode_ack(encode_ack("car-0/3/40", stored=False, duplicate=True))
    assert (ack.segment_id, ack.stored, ack.duplicate, ack.reason, ack.durable) == ("car-0/3/40", False, True, "", True)
    refused = decode_ack(encode_ack("car-0/3/41", False, False, reason="segment steps are not consecutive"))
    assert not refused.durable and "consecutive" in refused.reason
    values = {"losses/total": 0.25, "perf/steps": np.int64(800), "charts/mode": "lbb", "flag": True, "lr": np.float32(3e-4)}
    m = decode_metrics(encode_metrics("learner", "0", values))
    assert (m.role, m.id) == ("learner", "0")
    assert m.values == {"losses/total": 0.25, "perf/steps": 800, "charts/mode": "lbb", "flag": 1, "lr": float(np.float32(3e-4))}


def _through_the_wire(arr: codec.Array) -> codec.Array:
    return msgspec.msgpack.decode(msgspec.msgpack.encode(arr), type=codec.Array)


def test_array_codec_covers_the_allowed_dtypes():
    for dtype in codec.ARRAY_DTYPES:
        a = (np.arange(24) % 2).astype(dtype).reshape(2, 3, 4)
        b = decode_array(_through_the_wire(encode_array(a)), "a")
        assert b.dtype == a.dtype and b.shape == a.shape and b.tobytes() == a.tobytes()
        assert not b.flags.writeable
    big_endian = np.arange(5, dtype=">f4")
    assert decode_array(_through_the_wire(encode_array(big_endian)), "a").tolist() == big_endian.tolist()
    with pytest.raises(CodecError, match="dtype complex128"):
        encode_array(np.zeros(2, complex))


def test_decoded_arrays_are_views_of_the_received_bytes():
    """No copy on receipt: a segment's arrays point into the payload itself, read-only even from a writable buffer."""
    payload = bytearray(encode_segment(make_segment()))
    seg = decode_segment(payload)
    base = np.frombuffer(payload, np.uint8)
    assert np.shares_memory(seg.frames, base) and np.shares_memory(seg.speed, base)
    assert not seg.frames.flags.writeable and not seg.label.flags.writeable


# -- refusals ---------------------------------------------------------------------------


def _set(path, value):
    def edit(obj):
        *parents, last = path.split(".")
        for p in parents:
            obj = obj[p]
        obj[last] = value

    return edit


def _frames_data(obj):
    obj["frames"]["data"] = obj["frames"]["data"][:-1]


def _bool_byte_2(obj):
    obj["labelled"]["data"] = b"\x02" + obj["labelled"]["data"][1:]


def _speed_nan(obj):
    speed = np.frombuffer(obj["speed"]["data"], "<f4").copy()
    speed[3] = np.nan
    obj["speed"]["data"] = speed.tobytes()


def _speed_as_float64(obj):
    obj["speed"] = {"dtype": "float64", "shape": [12], "data": bytes(8 * 12)}


def _too_many_steps(obj):
    obj["steps"] = {"dtype": "int64", "shape": [20_000], "data": np.arange(20_000, dtype="<i8").tobytes()}


def _del(key):
    def edit(obj):
        del obj[key]

    return edit


SEGMENT = encode_segment(make_segment())
STATE = state_bytes()
VERDICT = verdict_bytes()

MALFORMED = {
    # name: (decoder, bytes, what the error must say)
    "garbage": (decode_segment, b"\xc1\xff\x00garbage", "not a valid msgpack"),
    "empty": (decode_state, b"", "empty"),
    "not bytes": (decode_state, "a string", "expected bytes"),
    "truncated segment": (decode_segment, SEGMENT[: len(SEGMENT) // 2], "not a valid msgpack"),
    "truncated state": (decode_state, STATE[:-1], "not a valid msgpack"),
    "trailing bytes": (decode_verdict, VERDICT + b"\x00", "not a valid msgpack"),
    "not a map": (decode_ack, msgpack.packb([1, 2, 3]), "ack: Expected `object`, got `array`"),
    "wrong version": (decode_segment, repack(SEGMENT, _set("v", SCHEMA_VERSION + 1)), "schema version 2"),
    "version as bool": (decode_state, repack(STATE, _set("v", True)), "schema version"),
    "wrong kind": (decode_state, VERDICT, "expected a 'state' message"),
    "unknown field": (decode_verdict, repack(VERDICT, _set("color", "red")), "verdict: Object contains unknown field `color`"),
    "missing field": (decode_verdict, repack(VERDICT, _del("step")), "verdict: Object missing required field `step`"),
    "NaN in features": (decode_state, repack(STATE, _set("features.speed", math.nan)), "features.speed: not finite"),
    "inf in extras": (decode_state, repack(STATE, _set("extra.subgoal_distance", math.inf)), "extra.subgoal_distance: not finite"),
    "string feature": (decode_state, repack(STATE, _set("features.gap", "far")), "state.features.gap: Expected `float`, got `str`"),
    "missing feature": (decode_state, repack(STATE, lambda o: o["features"].pop("ttc")), "state.features: Object missing required field `ttc`"),
    "bool as int": (decode_state, repack(STATE, _set("episode", True)), "state.episode: Expected `int`, got `bool`"),
    "driver out of range": (decode_state, repack(STATE, _set("driver", 2)), "state.driver: Expected `int` <= 1"),
    "bad actor id": (decode_state, repack(STATE, _set("actor_id", "car/0")), "actor_id"),
    "oversized state": (decode_state, b"\x80" * (MAX_MESSAGE_BYTES["state"] + 1), "over the 65536-byte cap"),
    "oversized segment": (decode_segment, bytes(MAX_MESSAGE_BYTES["segment"] + 1), "over the 67108864-byte cap"),
    "shape/bytes mismatch": (decode_segment, repack(SEGMENT, _frames_data), "needs 490 bytes, got 489"),
    "wrong dtype": (decode_segment, repack(SEGMENT, _speed_as_float64), "speed: dtype float64, expected float32"),
    "dtype not allowed": (decode_segment, repack(SEGMENT, _set("speed.dtype", "object")), "speed.dtype: Invalid enum value 'object'"),
    "negative shape": (decode_segment, repack(SEGMENT, _set("frames.shape", [14, -7, -5])), "frames.shape[1]: Expected `int` >= 0"),
    "huge shape": (decode_segment, repack(SEGMENT, _set("frames.shape", [2**40, 2**40, 2**40])), "at most"),
    "huge frame side": (decode_segment, repack(SEGMENT, _set("frames.shape", [14, 4096, 1])), "axis 1 is 4096, at most 1024"),
    "too many steps": (decode_segment, repack(SEGMENT, _too_many_steps), "axis 0 is 20000, at most 10000"),
    "shape not a list": (decode_segment, repack(SEGMENT, _set("speed.shape", 12)), "speed.shape: Expected `array`, got `int`"),
    "bool in shape": (decode_segment, repack(SEGMENT, _set("speed.shape", [True])), "speed.shape[0]: Expected `int`, got `bool`"),
    "wrong ndim": (decode_segment, repack(SEGMENT, _set("speed.shape", [3, 4])), "has 2 dimensions, expected 1"),
    "bool byte 2": (decode_segment, repack(SEGMENT, _bool_byte_2), "bytes other than 0 and 1"),
    "NaN in segment": (decode_segment, repack(SEGMENT, _speed_nan), "speed has non-finite values"),
    "array as list": (decode_segment, repack(SEGMENT, _set("speed", [1.0] * 12)), "segment.speed: Expected `object`, got `array`"),
    "unknown mode": (decode_segment, repack(SEGMENT, _set("mode", "hg-dagger")), "segment.mode: Invalid enum value 'hg-dagger'"),
    "stack too big": (decode_segment, repack(SEGMENT, _set("stack", 99)), "segment.stack: Expected `int` <= 16"),
    "stack disagrees with frames": (decode_segment, repack(SEGMENT, _set("stack", 2)), "segment frames: expected"),
    "extension type": (
        decode_ack,
        msgpack.packb({"v": 1, "kind": "ack", "segment_id": msgpack.ExtType(5, b"x"), "stored": True, "duplicate": False}),
        "ack.segment_id: Expected `str`, got `ext`",
    ),
    "timestamp": (
        decode_ack,
        msgpack.packb({"v": 1, "kind": "ack", "segment_id": msgpack.Timestamp(1, 0), "stored": True, "duplicate": False}),
        "ack.segment_id: Expected `str`, got `ext`",
    ),
    "deep nesting": (decode_metrics, b"\x91" * 50_000, "metrics: Expected `object`, got `array`"),
    "illegal brake": (decode_verdict, repack(VERDICT, _set("action", [0.0, 0.5])), "brake 0.5 is not 0 or 1"),
    "illegal steer": (decode_verdict, repack(VERDICT, _set("action", [1.5, 0.0])), "steer 1.5 outside"),
    "NaN action": (decode_verdict, repack(VERDICT, _set("action", [math.nan, 0.0])), "action: not finite"),
    "action as text": (decode_verdict, repack(VERDICT, _set("action", ["0.1", "1"])), "verdict.action[0]: Expected `float`, got `str`"),
    "takeover without action": (decode_verdict, repack(VERDICT, _set("action", None)), "must carry the expert's action"),
    "ack flag not bool": (decode_ack, repack(encode_ack("s", True, False), _set("stored", 1)), "ack.stored: Expected `bool`, got `int`"),
    "metric NaN": (decode_metrics, repack(encode_metrics("learner", "0", {"x": 1.0}), _set("values.x", math.nan)), "values.x: not finite"),
    "metric list": (
        decode_metrics,
        repack(encode_metrics("learner", "0", {"x": 1.0}), _set("values.x", [1])),
        "metrics.values[...]: Expected `bool | int | float | str`, got `array`",
    ),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_messages_are_refused_with_a_clear_error(name):
    decoder, data, says = MALFORMED[name]
    with pytest.raises(CodecError) as e:
        decoder(data)
    assert says in str(e.value)


def test_encoders_refuse_what_a_receiver_would():
    bad = make_segment()
    bad.label[bad.labelled.argmax(), 0] = np.nan
    with pytest.raises(CodecError, match="non-finite"):
        encode_segment(bad)
    with pytest.raises(CodecError, match="steps are not consecutive"):
        encode_segment(dataclasses.replace(make_segment(), steps=np.array([1, 2, 4] + list(range(5, 14)), np.int64)))
    with pytest.raises(CodecError, match="brake"):
        encode_verdict("car-0", Verdict(episode=0, step=0, takeover=True, danger=True, action=np.array([0.0, 0.3], np.float32)))
    with pytest.raises(CodecError, match="not finite"):
        encode_metrics("learner", "0", {"loss": float("nan")})
    with pytest.raises(CodecError, match="features.speed"):
        encode_state("car-0", 0, make_features(speed=float("inf")), policy_version=0, driver=0)
    with pytest.raises(CodecError, match="over the 65536-byte cap"):
        encode_state("car-0", 0, make_features(), {f"k{i}": "x" * 1024 for i in range(64)}, policy_version=0, driver=0)


def test_segment_over_its_cap_is_refused_before_sending(monkeypatch):
    monkeypatch.setitem(MAX_MESSAGE_BYTES, "segment", 1000)
    with pytest.raises(CodecError, match="over the 1000-byte cap"):
        encode_segment(make_segment())


# -- fuzz -------------------------------------------------------------------------------

from common.codec import (  # noqa: E402 - the monitor's messages, fuzzed with the rest
    CameraMessage,
    RoadMessage,
    SummaryMessage,
    decode_camera,
    decode_road,
    decode_summary,
    encode_camera,
    encode_road,
    encode_summary,
)

CAMERA = CameraMessage("car-0", 3, 12, 2.4, 1, "left", 1, np.arange(64, dtype=np.uint8).reshape(8, 8))
ROAD = RoadMessage("car-0", "racetrack", (np.array([[0, 0], [1, 2]], np.float32), np.array([[5, 5], [6, 6], [7, 8]], np.float32)))
SUMMARY = SummaryMessage("car-0/3/12", "car-0", 3, "lbb", 12, 30, 15, 4, 5, 2, 900)

DECODERS = (decode_segment, decode_state, decode_verdict, decode_ack, decode_metrics, decode_camera, decode_road, decode_summary)
VALID = (
    encode_camera(CAMERA),
    encode_road(ROAD),
    encode_summary(SUMMARY),
    SEGMENT,
    encode_segment(make_segment(n=3, stack=1, hw=(2, 2), seed=1)),
    STATE,
    VERDICT,
    encode_verdict("car-1", Verdict(episode=0, step=0, takeover=False, danger=False)),
    encode_ack("car-0/3/40", True, False),
    encode_metrics("actor", "car-0", {"charts/distance": 12.5, "n": 3}),
)


def _mutate(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    how = rng.integers(5)
    if how == 0:  # flip bits
        for _ in range(rng.integers(1, 9)):
            b[rng.integers(len(b))] ^= 1 << int(rng.integers(8))
    elif how == 1:  # overwrite bytes, biased towards msgpack type markers
        for _ in range(rng.integers(1, 5)):
            b[rng.integers(len(b))] = int(
                rng.choice([0x00, 0x7F, 0x80, 0x90, 0xA0, 0xC0, 0xC2, 0xC4, 0xCA, 0xCB, 0xCF, 0xD3, 0xDC, 0xDE, 0xFF, rng.integers(256)])
            )
    elif how == 2:
        b = b[: rng.integers(len(b))]
    elif how == 3:
        at = rng.integers(len(b) + 1)
        b[at:at] = rng.integers(0, 256, rng.integers(1, 16), dtype=np.uint8).tobytes()
    else:
        b = bytearray(rng.integers(0, 256, rng.integers(0, 64), dtype=np.uint8).tobytes())
    return bytes(b)


RANDOM_VALUES = (
    None,
    True,
    0,
    -1,
    2**63,
    2**64 - 1,
    1.5,
    math.nan,
    math.inf,
    "",
    "x" * 300,
    "a/b",
    b"\x00",
    [],
    [1, 2],
    {},
    {"dtype": "uint8"},
    {"dtype": "uint8", "shape": [3], "data": b"\x01"},
)


def _structural_mutation(data: bytes, rng: np.random.Generator) -> bytes:
    """Replace one value somewhere in the message's tree with an ill-typed one."""
    obj = raw(data)
    node = obj
    while True:
        keys = list(node)
        key = keys[rng.integers(len(keys))]
        if isinstance(node[key], dict) and node[key] and rng.random() < 0.6:
            node = node[key]
            continue
        node[key] = RANDOM_VALUES[rng.integers(len(RANDOM_VALUES))]
        return msgpack.packb(obj, use_bin_type=True)


def test_fuzz_decoders_raise_only_codec_error():
    rng = np.random.default_rng(1234)
    accepted = refused = 0
    for i in range(2000):
        base = VALID[rng.integers(len(VALID))]
        data = _structural_mutation(base, rng) if i % 3 == 0 else _mutate(base, rng)
        for decode in DECODERS:
            try:
                decode(data)
                accepted += 1
            except CodecError:
                refused += 1
    # Most mutations must be caught; a few (a flipped bit in a frame) are legal messages.
    assert refused > 8000 and accepted > 0


# -- weights ------------------------------------------------------------------------------


def test_weights_round_trip_into_a_fresh_model_and_bad_ones_are_refused():
    import torch

    from common.codec import decode_weights, encode_weights
    from common.models import ModelSettings, build_model
    from common.weights import fingerprint, load_named_tensors, to_named_tensors

    torch.manual_seed(0)
    a = build_model(ModelSettings(policy="subgoal", frame_size=36))
    b = build_model(ModelSettings(policy="subgoal", frame_size=36))
    data = encode_weights(to_named_tensors(a, 7), "subgoal", fingerprint(a))
    msg = decode_weights(data)
    assert (msg.version, msg.policy, msg.fingerprint) == (7, "subgoal", fingerprint(b))
    assert load_named_tensors(b, msg.payload) == 7
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    for bad in (data[:-10], b"\x00" * 10, data.replace(b"weights", b"weightz", 1)):
        with pytest.raises(CodecError):
            decode_weights(bad)
    tensors = [{"name": "a", "dtype": "float32", "shape": [1], "data": bytes(4)}, {"name": "b\nc", "dtype": "float32", "shape": [1], "data": bytes(4)}]
    with pytest.raises(CodecError, match=r"weights.tensors\[1\]: name or dtype contains control characters"):
        encode_weights({"version": 1, "tensors": tensors}, "subgoal", "f" * 64)
    with pytest.raises(CodecError, match=r"weights.tensors\[0\].shape\[0\]: Expected `int` >= 0"):
        encode_weights({"version": 1, "tensors": [{**tensors[0], "shape": [-1]}]}, "subgoal", "f" * 64)


def test_schedule_and_report_round_trip_and_refusals():
    from common.codec import ReportMessage, ScheduleMessage, decode_report, decode_schedule, encode_report, encode_schedule

    sched = ScheduleMessage(iteration=2, phase="drive", version=2, minutes=1.5, collect="lbb", k=5, m=5, m_post=5, demo_segment_steps=100)
    assert decode_schedule(encode_schedule(sched)) == sched
    with pytest.raises(CodecError, match="phase"):
        encode_schedule(dataclasses.replace(sched, phase="nap"))
    with pytest.raises(CodecError, match="version"):
        encode_schedule(dataclasses.replace(sched, version=-2))
    report = ReportMessage(actor_id="car-1", iteration=2, phase="drive", segments=7, metrics={"takeovers": 3, "distance": 120.5, "kept/lbb": 40})
    assert decode_report(encode_report(report)) == report
    with pytest.raises(CodecError, match="not finite|finite"):
        encode_report(dataclasses.replace(report, metrics={"distance": float("nan")}))
    with pytest.raises(CodecError, match="Expected `bool | int | float`, got `str`"):
        encode_report(dataclasses.replace(report, metrics={"distance": "far"}))
    with pytest.raises(CodecError):
        decode_report(encode_schedule(sched))


def test_camera_road_and_summary_round_trip_and_refusals():
    cam = decode_camera(encode_camera(CAMERA))
    assert (cam.actor_id, cam.step, cam.command_name, cam.driver) == ("car-0", 12, "left", 1)
    assert np.array_equal(cam.frame, CAMERA.frame)
    with pytest.raises(CodecError, match="command"):
        encode_camera(dataclasses.replace(CAMERA, command=4))
    with pytest.raises(CodecError, match="ndim|dimensions"):
        encode_camera(dataclasses.replace(CAMERA, frame=np.zeros((2, 8, 8), np.uint8)))
    road = decode_road(encode_road(ROAD))
    assert road.scenario == "racetrack" and [line.tolist() for line in road.lines] == [line.tolist() for line in ROAD.lines]
    with pytest.raises(CodecError, match=">= 2 points"):
        encode_road(dataclasses.replace(ROAD, lines=(np.zeros((1, 2), np.float32),)))
    with pytest.raises(CodecError, match="finite"):
        encode_road(dataclasses.replace(ROAD, lines=(np.array([[0, 0], [np.nan, 1]], np.float32),)))
    body = raw(encode_road(ROAD))
    body["lengths"] = {"dtype": "int64", "shape": [1], "data": np.array([4], "<i8").tobytes()}  # claims 4 of 5 points
    with pytest.raises(CodecError, match="add up"):
        decode_road(msgpack.packb(body, use_bin_type=True))
    assert decode_summary(encode_summary(SUMMARY)) == SUMMARY
    with pytest.raises(CodecError, match="mode"):
        encode_summary(dataclasses.replace(SUMMARY, mode="all"))
    with pytest.raises(CodecError, match="last_step"):
        encode_summary(dataclasses.replace(SUMMARY, last_step=3))
