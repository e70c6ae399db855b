"""Training throughput: samples/s of `Learner.train` per policy, trunk and precision, against fp32 in the same run.

`lfi bench --only train` prints `train_throughput`'s rows. Each (policy, trunk) trains
an fp32 learner and one in the fastest precision the device has, on the same
synthetic data set (random 84×84 frames: the step costs the same as on real ones),
in alternating rounds, so both see the same machine load; a row reports each one's
median round, their ratio, and the rate of batch assembly alone (the prefetch thread's
ceiling: a GPU faster than it waits for batches)::

    for row in train_throughput(device="cpu", seconds=10):
        print(format_row(row))

A sample is one training example: one observation for the branched policy, three
(o_t, o_{t+k}, o_r) for the sub-goal policy, as in the learner's own samples/s.

`train_under_load` measures how training holds up beside other work: one fp32 learner
per policy trains in rounds that alternate between an idle machine and one with `load`
CPU-bound processes running beside it (paused between rounds, never restarted), and
reports each side's median and the per-round ratios::

    for row in train_under_load(loads=(1, 2)):
        print(format_load_row(row))
"""

from __future__ import annotations

import contextlib
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

from common.model_settings import Encoder
from common.models import ModelSettings
from common.policy_kind import PolicyKind
from common.segment import Segment
from services.learner.batches import draw_batch
from services.learner.dataset import SegmentStore
from services.learner.device import precision_name, resolve_device, resolve_precision
from services.learner.device_choices import Device, Precision
from services.learner.learner import Learner, LearnerSettings

ROUNDS = 3
"""Timed rounds per learner; the median is reported."""
LOAD_HEADER = "policy | trunk | threads | OMP_WAIT_POLICY | busy processes | idle samples/s | loaded samples/s | loaded / idle (rounds: min-max)"
BUSY_LOOP = "import ctypes, signal\nctypes.CDLL(None).prctl(1, signal.SIGKILL, 0, 0, 0)\nwhile True:\n    pass\n"
"""A CPU-bound process that dies with its parent (prctl PR_SET_PDEATHSIG), so a killed bench leaves none behind."""
HEADER = "policy | trunk | device | batch | fp32 samples/s | precision | samples/s | ratio | batch assembly alone, samples/s"


def synthetic_segment(i: int, steps: int = 100, stack: int = 4, side: int = 84) -> Segment:
    """A demonstration-like segment of random frames: all steps labelled but the k look-ahead."""
    rng = np.random.default_rng(i)
    labelled = np.ones(steps, dtype=bool)
    labelled[-5:] = False
    return Segment(
        segment_id=f"bench/{i}/0",
        actor_id="bench",
        episode=i,
        mode="demo",
        stack=stack,
        steps=np.arange(steps, dtype=np.int64),
        frames=rng.integers(0, 256, (stack - 1 + steps, side, side), dtype=np.uint8),
        speed=rng.uniform(0, 20, steps).astype(np.float32),
        command=rng.integers(0, 3, steps).astype(np.int8),
        action=np.zeros((steps, 2), np.float32),
        label=np.stack([rng.uniform(-1, 1, steps), rng.integers(0, 2, steps)], axis=1).astype(np.float32),
        labelled=labelled,
        backtracked=np.zeros(steps, bool),
        driver=np.ones(steps, np.uint8),
        policy_version=np.zeros(steps, np.int64),
        sim_time=np.arange(steps) * 0.2,
        distance=np.arange(steps) * 2.0,
    )


def _rate(learner: Learner, steps: int) -> float:
    return learner.train(steps, progress_every=0)["samples_per_s"]


def compare(store: SegmentStore, policy: str, encoder: str, device: str, seconds: float, batch_size: int, threads: int) -> dict:
    """fp32 against the device's fast precision for one (policy, trunk), in alternating rounds of about `seconds` / 2 / ROUNDS each."""
    dev = resolve_device(device)
    fast = precision_name(resolve_precision("auto", dev))
    learners = {}
    for precision in dict.fromkeys(("fp32", fast)):
        settings = LearnerSettings(
            policy=PolicyKind(policy),
            batch_size=batch_size,
            threads=threads,
            device=Device(device),
            precision=Precision(precision),
            model=ModelSettings(encoder=Encoder(encoder)),
        )
        learners[precision] = Learner(settings, store)
    # Warm-up: oneDNN/cuDNN (and CUDA itself) build their kernels on the first step;
    # the second one's time sizes the rounds.
    for learner in learners.values():
        _rate(learner, 1)
    step_s = {p: batch_size / _rate(lr, 1) for p, lr in learners.items()}
    steps = {p: max(1, round(seconds / len(learners) / ROUNDS / step_s[p])) for p in learners}
    rates: dict[str, list[float]] = {p: [] for p in learners}
    for _ in range(ROUNDS):
        for p, learner in learners.items():
            rates[p].append(_rate(learner, steps[p]))
    base = statistics.median(rates["fp32"])
    rate = statistics.median(rates[fast])
    return {
        "policy": policy,
        "trunk": encoder,
        "device": str(dev),
        "batch": batch_size,
        "fp32": base,
        "precision": fast,
        "rate": rate,
        "ratio": rate / base,
        "assembly": assembly_rate(learners[fast], min(1.0, seconds / 10)),
    }


def assembly_rate(learner: Learner, seconds: float) -> float:
    """Samples/s of batch assembly alone (sampling, augmentation, pinning), in one thread as the prefetcher does it.

    The ceiling of training throughput: a GPU that outruns it waits for batches."""
    rng, augment_rng = np.random.default_rng(0), torch.Generator().manual_seed(0)
    draws, start = 0, time.perf_counter()
    while draws < 2 or time.perf_counter() - start < seconds:
        draw_batch(learner.recipe, learner.sampler, rng, augment_rng)
        draws += 1
    return draws * learner.settings.batch_size / (time.perf_counter() - start)


def train_throughput(
    device: str = "cpu", seconds: float = 10.0, batch_size: int | None = None, threads: int = 2, policies=("branched", "subgoal"), encoders=("small", "resnet")
) -> list[dict]:
    """One `compare` row per (policy, trunk); batch 64 on the CPU and 512 on a GPU unless given."""
    batch = batch_size or (512 if resolve_device(device).type == "cuda" else 64)
    with synthetic_store() as store:
        return [compare(store, policy, encoder, device, seconds, batch, threads) for policy in policies for encoder in encoders]


@contextlib.contextmanager
def synthetic_store(segments: int = 40):
    """A temporary data set of `segments` synthetic segments, every training benchmark's input."""
    with tempfile.TemporaryDirectory() as d:
        store = SegmentStore(Path(d) / "dataset")
        try:
            for i in range(segments):
                store.add(synthetic_segment(i))
            yield store
        finally:
            store.close()


def format_row(row: dict) -> str:
    return (
        f"{row['policy']} | {row['trunk']} | {row['device']} | {row['batch']} | {row['fp32']:.0f} | "
        f"{row['precision']} | {row['rate']:.0f} | {row['ratio']:.2f} | {row['assembly']:.0f}"
    )


@contextlib.contextmanager
def busy_processes(n: int) -> Iterator[Callable[[bool], None]]:
    """`n` busy-loop processes at the bench's own priority, paused; yields ``running(on)`` that resumes or pauses them all."""
    procs = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(n)]

    def running(on: bool) -> None:
        for p in procs:
            os.kill(p.pid, signal.SIGCONT if on else signal.SIGSTOP)

    try:
        running(False)
        yield running
    finally:
        for p in procs:
            p.kill()
            p.wait()


def ratio_spread(idle: list[float], loaded: list[float]) -> dict:
    """Medians of each side's rounds and the per-round ratios loaded / idle (round i against round i): median, min, max."""
    ratios = [b / a for a, b in zip(idle, loaded, strict=True)]
    return {
        "idle": statistics.median(idle),
        "loaded": statistics.median(loaded),
        "ratio": statistics.median(ratios),
        "ratio_min": min(ratios),
        "ratio_max": max(ratios),
    }


def under_load(store: SegmentStore, policy: str, load: int, seconds: float, threads: int, rounds: int = ROUNDS, batch_size: int = 64) -> dict:
    """Samples/s of an fp32 learner (small trunk, CPU) idle and beside `load` busy processes, in alternating rounds of ~`seconds` / 2 / `rounds` each."""
    settings = LearnerSettings(policy=PolicyKind(policy), batch_size=batch_size, threads=threads, device=Device.cpu, precision=Precision.fp32)
    learner = Learner(settings, store)
    _rate(learner, 1)
    steps = max(1, round(seconds / 2 / rounds / (batch_size / _rate(learner, 1))))
    idle: list[float] = []
    loaded: list[float] = []
    with busy_processes(load) as running:
        for _ in range(rounds):
            idle.append(_rate(learner, steps))
            running(True)
            time.sleep(0.2)  # the busy processes are on the cores before the round starts
            try:
                loaded.append(_rate(learner, steps))
            finally:
                running(False)
    return {"policy": policy, "trunk": "small", "threads": threads, "wait_policy": os.environ.get("OMP_WAIT_POLICY", "(unset)"), "load": load} | ratio_spread(
        idle, loaded
    )


def train_under_load(loads=(1, 2), seconds: float = 10.0, threads: int = 2, policies=("branched", "subgoal")) -> list[dict]:
    """One `under_load` row per (policy, number of busy processes), on the CPU, on the same synthetic data set."""
    with synthetic_store() as store:
        return [under_load(store, policy, load, seconds, threads) for policy in policies for load in loads]


def format_load_row(row: dict) -> str:
    return (
        f"{row['policy']} | {row['trunk']} | {row['threads']} | {row['wait_policy']} | {row['load']} | {row['idle']:.0f} | {row['loaded']:.0f} | "
        f"{row['ratio']:.2f} ({row['ratio_min']:.2f}-{row['ratio_max']:.2f})"
    )
