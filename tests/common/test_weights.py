"""Weights as named tensors: an exact round trip through msgpack (bfloat16 on the wire: within its rounding),
loaded into the model's own parameters in place, and every kind of bad payload refused before the target model
is touched."""

import copy

import msgpack
import numpy as np
import pytest
import torch

from common.models import ModelSettings, build_model
from common.weights import MAX_ABS_WEIGHT, WeightsError, check_named_tensors, fingerprint, load_named_tensors, to_named_tensors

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


def branched_pair_with_an_integer_buffer():
    """A branched model with an int64 buffer, and a copy whose every tensor differs from it."""
    source = model(0, ModelSettings(**{**SETTINGS.__dict__, "policy": "branched"}))
    source.register_buffer("steps_seen", torch.tensor([3, -4], dtype=torch.int64))
    target = copy.deepcopy(source)
    with torch.no_grad():
        target.steps_seen.zero_()
        for p in target.parameters():
            p.add_(1.0)
    return source, target


def test_round_trip_keeps_integer_buffers_and_works_for_branched():
    source, target = branched_pair_with_an_integer_buffer()
    assert load_named_tensors(target, to_named_tensors(source, 0)) == 0
    assert_bitwise_equal(source.state_dict(), target.state_dict())


def test_loading_copies_into_the_models_own_parameters_in_place():
    source, target = model(0), model(1)
    params = [(p, p.data_ptr()) for p in target.parameters()]
    load_named_tensors(target, msgpack.unpackb(msgpack.packb(to_named_tensors(source, 2))))
    assert [(p, p.data_ptr()) for p in target.parameters()] == params  # the same tensors, the same memory
    assert all(p is q for (p, _), q in zip(params, target.parameters()))
    assert_bitwise_equal(source.state_dict(), target.state_dict())
    assert all(not p.grad_fn and p.requires_grad for p in target.parameters())  # still leaves autograd can train


def test_checked_tensors_are_views_of_the_received_bytes():
    wire = msgpack.packb(to_named_tensors(model(0), 2))
    payload = msgpack.unpackb(wire)
    checked = check_named_tensors(model(1), payload)
    entry = payload["tensors"][0]
    view = checked.tensors[entry["name"]]
    assert view.untyped_storage().data_ptr() == np.frombuffer(entry["data"], np.uint8).ctypes.data  # no copy
    assert checked.version == 2 and list(checked.tensors) == list(model(1).state_dict())


def test_bf16_on_the_wire_halves_the_bytes_and_loads_within_its_rounding():
    source, target = branched_pair_with_an_integer_buffer()
    full, narrow = to_named_tensors(source, 4), to_named_tensors(source, 4, bf16=True)
    sizes = {t["name"]: (len(t["data"]), t["dtype"]) for t in narrow["tensors"]}
    assert sizes["steps_seen"] == (16, "int64")  # only float32 is narrowed
    assert all(dtype == "bfloat16" for name, (_, dtype) in sizes.items() if name != "steps_seen")
    full_bytes, narrow_bytes = sum(len(t["data"]) for t in full["tensors"]), sum(n for n, _ in sizes.values())
    assert narrow_bytes == (full_bytes - 16) // 2 + 16
    assert load_named_tensors(target, msgpack.unpackb(msgpack.packb(narrow))) == 4
    got, want = target.state_dict(), source.state_dict()
    assert torch.equal(got["steps_seen"], want["steps_seen"])
    worst = 0.0
    for name, tensor in want.items():
        if tensor.dtype == torch.float32:
            assert got[name].dtype == torch.float32, name  # widened back
            assert torch.equal(got[name], tensor.to(torch.bfloat16).float()), name  # exactly bf16's round to nearest
            worst = max(worst, float(((got[name] - tensor).abs() / tensor.abs().clamp_min(1e-30)).max()))
    assert 0 < worst <= 2**-8  # 8 significant bits: off by at most half a unit in the last one


def test_only_float32_may_come_as_bf16():
    source = model(0)
    source.register_buffer("steps_seen", torch.tensor([3, -4], dtype=torch.int64))
    payload = to_named_tensors(source, 1)
    entry(payload, "steps_seen").update(dtype="bfloat16", data=bytes(4))
    with pytest.raises(WeightsError, match="steps_seen.*dtype 'bfloat16', model has 'int64'"):
        load_named_tensors(copy.deepcopy(source), payload)


def test_bf16_weights_out_of_range_are_refused():
    target = model(1)
    before = snapshot(target)
    for value in (np.nan, np.inf, -2e3):
        payload = to_named_tensors(model(0), 3, bf16=True)
        e = entry(payload, NAME)
        data = torch.frombuffer(bytearray(e["data"]), dtype=torch.bfloat16)
        data[5] = value
        e["data"] = data.view(torch.uint8).numpy().tobytes()
        with pytest.raises(WeightsError, match="bottom.net.0.weight.*(non-finite|magnitude)"):
            load_named_tensors(target, payload)
    assert_bitwise_equal(before, target.state_dict())


def test_the_range_is_inclusive_and_checked_on_both_sides():
    target = model(1)
    for value, ok in ((MAX_ABS_WEIGHT, True), (-MAX_ABS_WEIGHT, True), (np.nextafter(np.float32(MAX_ABS_WEIGHT), np.float32(np.inf)), False), (-1.5e3, False)):
        payload = to_named_tensors(model(0), 1)
        poison(value)(payload)
        if ok:
            assert load_named_tensors(target, payload) == 1
        else:
            with pytest.raises(WeightsError, match="magnitude"):
                load_named_tensors(target, payload)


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
        (poison(-np.inf), "bottom.net.0.weight.*non-finite"),
        (poison(-5e3), "bottom.net.0.weight.*magnitude 5e\\+03"),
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
