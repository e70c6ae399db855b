"""Weights as named tensors: an exact round trip through msgpack, and every kind of
bad payload refused before the target model is touched."""

import copy

import msgpack
import numpy as np
import pytest
import torch

from common.models import ModelSettings, build_model
from common.weights import WeightsError, fingerprint, load_named_tensors, to_named_tensors

SETTINGS = ModelSettings(policy="subgoal", frame_stack=2, frame_size=36, feature_dim=32, goal_dim=8, hidden=16)


def model(seed, settings=SETTINGS):
    torch.manual_seed(seed)
    return build_model(settings)


def snapshot(m):
    return {k: v.clone() for k, v in m.state_dict().items()}


def assert_bitwise_equal(state, other):
    assert list(state) == list(other)
    for name in state:
        assert state[name].dtype == other[name].dtype, name
        assert state[name].numpy().tobytes() == other[name].numpy().tobytes(), name


def test_round_trip_is_bitwise_exact_through_msgpack():
    source, target = model(0), model(1)
    payload = to_named_tensors(source, version=7)
    assert payload["version"] == 7
    first = payload["tensors"][0]
    assert set(first) == {"name", "dtype", "shape", "data"}
    assert first["dtype"] == "float32" and isinstance(first["data"], bytes)
    expected = source.state_dict()[first["name"]].numpy().astype("<f4").tobytes()
    assert first["data"] == expected  # little-endian raw bytes
    wire = msgpack.unpackb(msgpack.packb(payload))  # nothing pickled: a plain codec carries it
    assert load_named_tensors(target, wire) == 7
    assert_bitwise_equal(source.state_dict(), target.state_dict())


def test_round_trip_keeps_integer_buffers_and_works_for_branched():
    source = model(0, ModelSettings(**{**SETTINGS.__dict__, "policy": "branched"}))
    source.register_buffer("steps_seen", torch.tensor([3, -4], dtype=torch.int64))
    target = copy.deepcopy(source)
    with torch.no_grad():
        target.steps_seen.zero_()
        for p in target.parameters():
            p.add_(1.0)
    assert load_named_tensors(target, to_named_tensors(source, 0)) == 0
    assert_bitwise_equal(source.state_dict(), target.state_dict())


def test_fingerprint_depends_on_architecture_not_values():
    assert fingerprint(model(0)) == fingerprint(model(1))
    assert fingerprint(model(0)) != fingerprint(model(0, ModelSettings(**{**SETTINGS.__dict__, "n_commands": 4})))
    assert fingerprint(model(0)) != fingerprint(model(0, ModelSettings(**{**SETTINGS.__dict__, "hidden": 32})))


def entry(payload, name):
    return next(t for t in payload["tensors"] if t["name"] == name)


NAME = "bottom.net.0.weight"


def rename(p):
    entry(p, NAME)["name"] = "bottom.net.0.weights"


def drop(p):
    p["tensors"] = [t for t in p["tensors"] if t["name"] != NAME]


def duplicate(p):
    p["tensors"].append(dict(entry(p, NAME)))


def reshape(p):
    e = entry(p, NAME)
    e["shape"] = [e["shape"][1], e["shape"][0]]


def retype(p):
    e = entry(p, NAME)
    e["dtype"] = "float64"
    e["data"] = np.frombuffer(e["data"], "<f4").astype("<f8").tobytes()


def truncate(p):
    entry(p, NAME)["data"] = entry(p, NAME)["data"][:-1]


def poison(value):
    def apply(p):
        e = entry(p, NAME)
        data = np.frombuffer(e["data"], "<f4").copy()
        data[5] = value
        e["data"] = data.tobytes()

    return apply


def set_version(v):
    def apply(p):
        p["version"] = v

    return apply


def extra_key(p):
    entry(p, NAME)["scale"] = 1.0


def not_bytes(p):
    entry(p, NAME)["data"] = list(entry(p, NAME)["data"])


@pytest.mark.parametrize(
    "corrupt, message",
    [
        (rename, "bottom.net.0.weight"),
        (drop, "missing \\['bottom.net.0.weight'\\]"),
        (duplicate, "appears twice"),
        (reshape, "bottom.net.0.weight.*shape"),
        (retype, "bottom.net.0.weight.*dtype 'float64'"),
        (truncate, "bottom.net.0.weight.*bytes"),
        (poison(np.nan), "bottom.net.0.weight.*non-finite"),
        (poison(np.inf), "bottom.net.0.weight.*non-finite"),
        (set_version(-1), "version"),
        (set_version(True), "version"),
        (set_version(1.0), "version"),
        (set_version("3"), "version"),
        (extra_key, "bottom.net.0.weight.*keys"),
        (not_bytes, "bottom.net.0.weight.*bytes"),
    ],
    ids=lambda x: getattr(x, "__name__", None) if callable(x) else None,
)
def test_bad_payload_is_refused_and_the_model_is_unchanged(corrupt, message):
    target = model(1)
    before = snapshot(target)
    # The bad tensor sits among good ones that would otherwise load first.
    payload = msgpack.unpackb(msgpack.packb(to_named_tensors(model(0), version=3)))
    corrupt(payload)
    with pytest.raises(WeightsError, match=message):
        load_named_tensors(target, payload)
    assert_bitwise_equal(before, target.state_dict())


def test_payload_from_another_architecture_is_refused():
    target = model(1)
    before = snapshot(target)
    other = to_named_tensors(model(0, ModelSettings(**{**SETTINGS.__dict__, "hidden": 32})), version=1)
    with pytest.raises(WeightsError, match="shape"):
        load_named_tensors(target, other)
    with pytest.raises(WeightsError, match="keys"):
        load_named_tensors(target, {"tensors": []})
    with pytest.raises(WeightsError, match="keys"):
        load_named_tensors(target, [1, 2])
    assert_bitwise_equal(before, target.state_dict())
    with pytest.raises(WeightsError, match="version"):
        to_named_tensors(target, -2)
    assert issubclass(WeightsError, ValueError)
