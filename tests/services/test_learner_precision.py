"""The learner's devices and precisions, and its prefetched batches: reproducible bit for
bit in every precision, the same draws as a serial loop, fp32 weights for the actors."""

import logging
import time

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.models import ModelSettings, build_model, frames_to_input
from common.weights import load_named_tensors
from factories import learner_segment, parameters
from services.learner.batches import Prefetcher
from services.learner.dataset import NothingToSample, SegmentStore
from services.learner.device import (
    DeviceError,
    cpu_flags,
    cpu_supports_bf16,
    resolve_device,
    resolve_precision,
)
from services.learner.learner import Learner, LearnerSettings, prefetch_depth

PRECISIONS = ["fp32", "bf16"]
STACK, SIDE = 4, 36


def make_in(tmp_path, policy, precision, name="a", seed=0, prefetch=2):
    settings = LearnerSettings(
        policy=policy, k=3, batch_size=16, seed=seed, threads=1, precision=precision, prefetch=prefetch, model=ModelSettings(frame_size=SIDE)
    )
    learner = Learner(settings, SegmentStore(tmp_path / name))
    for i in range(4):
        learner.add(learner_segment(i, varied=True))
    return learner


def close(learner):
    learner.store.close()


# -- reproducibility ------------------------------------------------------------------------


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("policy", ["branched", "subgoal"])
def test_same_seed_gives_identical_weights_in_each_precision(tmp_path, policy, precision):
    runs = []
    for name in ("a", "b"):
        learner = make_in(tmp_path, policy, precision, name)
        learner.train(4, progress_every=0)
        runs.append(learner.model.state_dict())
        close(learner)
    assert runs[0].keys() == runs[1].keys()
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])


@pytest.mark.skipif(not cpu_supports_bf16(), reason="this CPU has no native bfloat16")
def test_bf16_is_really_a_different_computation_from_fp32(tmp_path):
    # One after the other: dropout draws from torch's global generator, which each learner seeds.
    a = make_in(tmp_path, "subgoal", "fp32", "a")
    a.train(2, progress_every=0)
    b = make_in(tmp_path, "subgoal", "bf16", "b")
    b.train(2, progress_every=0)
    assert a.dtype == torch.float32 and b.dtype == torch.bfloat16
    diffs = [float((x - y).abs().max()) for x, y in zip(parameters(a), parameters(b))]
    close(a), close(b)
    # Same batches and dropout, so the weights stay close, but not equal.
    assert 0 < max(diffs) < 1e-2


@pytest.mark.parametrize("precision", PRECISIONS)
def test_prefetched_training_equals_the_serial_loop(tmp_path, precision):
    prefetched = make_in(tmp_path, "subgoal", precision, "a")
    prefetched.train(5, progress_every=0)
    serial = make_in(tmp_path, "subgoal", precision, "b", prefetch=0)
    for _ in range(5):
        serial.step()
    assert all(torch.equal(x, y) for x, y in zip(parameters(prefetched), parameters(serial)))
    # The generators stop where the serial loop's are: the next batch is the same too.
    assert prefetched.rng.bit_generator.state == serial.rng.bit_generator.state
    assert torch.equal(prefetched.augment_rng.get_state(), serial.augment_rng.get_state())
    close(prefetched), close(serial)


def test_segments_arriving_mid_round_are_sampled_from_the_next_step_as_before(tmp_path):
    """A segment stored between steps (the bus's ingest) joins at the next step, prefetch or not."""
    runs = []
    for name, prefetch in (("a", 2), ("b", 0)):
        learner = make_in(tmp_path, "branched", "fp32", name, prefetch=prefetch)
        calls = []

        def between(learner=learner, calls=calls):
            calls.append(1)
            if len(calls) in (3, 5):  # two arrivals, each after batches were prefetched
                learner.add(learner_segment(10 + len(calls), steer=-0.5, varied=True))

        learner.train(7, progress_every=0, between_steps=between)
        runs.append((parameters(learner), learner.rng.bit_generator.state))
        close(learner)
    assert all(torch.equal(x, y) for x, y in zip(runs[0][0], runs[1][0]))
    assert runs[0][1] == runs[1][1]


@pytest.mark.parametrize("precision", PRECISIONS)
def test_checkpoint_resumes_bit_for_bit_in_each_precision(tmp_path, precision):
    a = make_in(tmp_path, "subgoal", precision, "a")
    a.train(2, progress_every=0)
    a.publish()
    a.save(tmp_path / "ckpt")
    a.train(3, progress_every=0)
    b = make_in(tmp_path, "subgoal", precision, "b")
    assert b.restore(tmp_path / "ckpt")
    b.train(3, progress_every=0)
    assert all(torch.equal(x, y) for x, y in zip(parameters(a), parameters(b)))
    close(a), close(b)


# -- what the actors get ----------------------------------------------------------------------


@pytest.mark.parametrize("precision", PRECISIONS)
def test_published_weights_are_fp32_and_load_into_an_actors_model(tmp_path, precision):
    learner = make_in(tmp_path, "subgoal", precision)
    learner.train(2, progress_every=0)
    payload = learner.publish()
    assert {t["dtype"] for t in payload["tensors"]} == {"float32"}
    actor_model = build_model(learner.settings.model)
    assert load_named_tensors(actor_model, payload) == 0
    for (name, x), y in zip(actor_model.state_dict().items(), learner.model.state_dict().values()):
        assert x.is_contiguous() and x.device.type == "cpu", name
        assert torch.equal(x, y.cpu()), name
    close(learner)


# -- ψ's input ----------------------------------------------------------------------------------


@pytest.mark.parametrize("channels_last", [False, True])
def test_input_gives_the_bits_of_the_formula_for_every_pixel_value(channels_last):
    frames = torch.arange(256, dtype=torch.uint8).repeat(8).reshape(2, 4, 16, 16)
    formula = (frames.to(torch.float32) / 255.0 - 0.5) / 0.25
    layout = torch.channels_last if channels_last else torch.contiguous_format
    for dtype in (torch.float32, torch.bfloat16):
        x = frames_to_input(frames, dtype, channels_last)
        assert x.dtype == dtype and torch.equal(x, formula.to(dtype))
        assert x.is_contiguous(memory_format=layout)
    floats = frames.float()
    assert torch.equal(frames_to_input(floats, torch.float32, channels_last), formula)
    assert torch.equal(floats, frames.float())  # a float input is not changed in place


# -- device and precision choices -----------------------------------------------------------------


def test_device_choice():
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="device must be one of"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        assert resolve_device("auto") == torch.device("cpu")
        with pytest.raises(DeviceError, match="sees no CUDA device"):
            resolve_device("cuda")


def test_auto_takes_a_gpu_when_torch_sees_one(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    assert resolve_precision("auto", torch.device("cuda")) == torch.float32
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: True)
    assert resolve_precision("auto", torch.device("cuda")) == torch.bfloat16


def test_precision_choice_follows_the_cpu_flags(caplog):
    cpu = torch.device("cpu")
    assert resolve_precision("auto", cpu, flags={"avx2", "amx_bf16"}) == torch.bfloat16
    assert resolve_precision("auto", cpu, flags={"avx512_bf16"}) == torch.bfloat16
    assert resolve_precision("auto", cpu, flags={"avx2", "avx512f"}) == torch.float32
    assert resolve_precision("fp32", cpu, flags={"amx_bf16"}) == torch.float32
    with caplog.at_level(logging.WARNING):
        assert resolve_precision("bf16", cpu, flags=set()) == torch.bfloat16
    assert "emulated" in caplog.text
    with pytest.raises(ValueError, match="precision must be one of"):
        resolve_precision("fp16", cpu)


def test_cpu_flags_are_read_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: X\nflags\t\t: fpu sse avx512_bf16 amx_tile\n\nprocessor\t: 1\n")
    assert cpu_flags(info) == {"fpu", "sse", "avx512_bf16", "amx_tile"}
    assert cpu_flags(tmp_path / "missing") == set()


def test_cli_refuses_cuda_without_a_gpu(tmp_path):
    if torch.cuda.is_available():
        pytest.skip("a GPU is here")
    from services.cli import app

    for args in (["experiment", "--device", "cuda", "--runs-dir", str(tmp_path)], ["bench", "--only", "train", "--device", "cuda"]):
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 2, result.output
        assert "sees no CUDA device" in result.output
    assert not (tmp_path / "racetrack-subgoal-lbb-k5-s0").exists()  # refused before anything started


# -- the prefetcher on its own ------------------------------------------------------------------------


def counter_draws():
    rng = np.random.default_rng(7)
    return rng, (lambda: int(rng.integers(1 << 30))), (lambda: rng.bit_generator.state), (lambda s: setattr(rng.bit_generator, "state", s))


def test_prefetcher_hands_out_the_serial_sequence_and_rewinds_what_it_did_not():
    serial = [int(x) for x in np.random.default_rng(7).integers(1 << 30, size=10)]
    rng, draw, snapshot, restore = counter_draws()
    with Prefetcher(draw, count=10, snapshot=snapshot, restore=restore, depth=3) as batches:
        got = [batches.next() for _ in range(4)]
        deadline = time.monotonic() + 10
        while len(batches._ready) < 3 and time.monotonic() < deadline:  # let it run ahead as far as it may
            time.sleep(0.001)
    assert got == serial[:4]
    assert draw() == serial[4]  # the three drawn ahead were given back


def test_prefetcher_reraises_a_failed_draw_and_stops_after_count():
    rng, draw, snapshot, restore = counter_draws()
    calls = []

    def failing():
        calls.append(1)
        if len(calls) == 3:
            raise NothingToSample("empty")
        return draw()

    with Prefetcher(failing, count=5, snapshot=snapshot, restore=restore) as batches:
        batches.next(), batches.next()
        with pytest.raises(NothingToSample):
            batches.next()
    with Prefetcher(draw, count=1, snapshot=snapshot, restore=restore) as batches:
        batches.next()
        with pytest.raises(RuntimeError, match="handed out"):
            batches.next()


# -- lfi bench --only train ------------------------------------------------------------------------


def test_throughput_row_compares_fp32_with_the_fast_precision_on_the_same_data(tmp_path):
    from services.learner.throughput import compare, format_row, synthetic_segment

    with SegmentStore(tmp_path / "bench") as store:
        for i in range(3):
            store.add(synthetic_segment(i, steps=20))
        row = compare(store, "subgoal", "small", "cpu", seconds=0.5, batch_size=8, threads=1)
    assert row["precision"] == ("bf16" if cpu_supports_bf16() else "fp32")
    assert row["fp32"] > 0 and row["rate"] > 0 and row["assembly"] > 0
    assert row["ratio"] == pytest.approx(row["rate"] / row["fp32"])
    assert format_row(row).startswith("subgoal | small | cpu | 8 | ")


def test_batches_are_drawn_ahead_on_a_gpu_and_in_the_loop_on_the_cpu_unless_set():
    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    assert (prefetch_depth(None, cpu), prefetch_depth(None, gpu)) == (0, 2)
    assert (prefetch_depth(3, cpu), prefetch_depth(0, gpu)) == (3, 0)
