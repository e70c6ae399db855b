"""Test data shared by the test modules: small random segments and a reader of the data set's log.

Imported as ``factories`` (tests/conftest.py's folder is on sys.path)."""

import os

import numpy as np

from common.segment import Segment
from services.learner.dataset import HEADER, LOG_NAME

STACK, H, W = 3, 6, 5


def make_segment(i: int, n: int = 10, labelled=None, seed=None, hw: tuple[int, int] = (H, W), actor: str | None = None) -> Segment:
    """Segment i of actor "car-<i % 3>" (or ``actor``); frames random, so any frame mix-up shows."""
    rng = np.random.default_rng(i if seed is None else seed)
    if labelled is None:
        labelled = rng.random(n) < 0.5
        labelled[0] = True
    labelled = np.asarray(labelled, dtype=bool)
    n = len(labelled)
    episode, first = i // 7, 50 * i
    actor = f"car-{i % 3}" if actor is None else actor
    return Segment(
        segment_id=f"{actor}/{episode}/{first}",
        actor_id=actor,
        episode=episode,
        mode="lbb",
        stack=STACK,
        steps=np.arange(first, first + n, dtype=np.int64),
        frames=rng.integers(0, 256, (STACK - 1 + n, *hw), dtype=np.uint8),
        speed=rng.uniform(0, 30, n).astype(np.float32),
        command=rng.integers(0, 3, n).astype(np.int8),
        action=np.stack([rng.uniform(-1, 1, n), rng.integers(0, 2, n)], axis=1).astype(np.float32),
        label=np.stack([rng.uniform(-1, 1, n), rng.integers(0, 2, n)], axis=1).astype(np.float32),
        labelled=labelled,
        backtracked=labelled & (rng.random(n) < 0.3),
        driver=rng.integers(0, 2, n).astype(np.uint8),
        policy_version=np.full(n, i, dtype=np.int64),
        sim_time=np.arange(n) * 0.25,
        distance=np.arange(n) * 2.0,
    )


def learner_segment(i: int, n: int = 30, steer: float = 0.5, varied: bool = False, stack: int = 4, side: int = 36) -> Segment:
    """Segment i for training tests: a constant (steer, brake) target on random frames, the last 5
    steps unlabelled look-ahead; `varied` draws speeds and commands too (else 10 m/s, follow)."""
    rng = np.random.default_rng(i)
    labelled = np.ones(n, dtype=bool)
    labelled[-5:] = False
    frames = rng.integers(0, 256, (stack - 1 + n, side, side), dtype=np.uint8)
    speed = rng.uniform(0, 20, n).astype(np.float32) if varied else np.full(n, 10.0, np.float32)
    command = rng.integers(0, 3, n).astype(np.int8) if varied else np.zeros(n, np.int8)
    return Segment(
        segment_id=f"car/{i}/0",
        actor_id="car",
        episode=i,
        mode="lbb",
        stack=stack,
        steps=np.arange(n, dtype=np.int64),
        frames=frames,
        speed=speed,
        command=command,
        action=np.zeros((n, 2), np.float32),
        label=np.tile(np.float32([steer, 1.0]), (n, 1)),
        labelled=labelled,
        backtracked=np.zeros(n, bool),
        driver=np.ones(n, np.uint8),
        policy_version=np.zeros(n, np.int64),
        sim_time=np.arange(n) * 0.2,
        distance=np.arange(n) * 2.0,
    )


def parameters(learner) -> list:
    """A copy of a learner's parameters, to compare before and after."""
    return [p.detach().clone() for p in learner.model.parameters()]


def record_offsets(path) -> list[int]:
    """Where each record of an undamaged log starts (and where the file ends)."""
    data, out, pos = path.read_bytes(), [], 0
    while pos < len(data):
        out.append(pos)
        _, length, _ = HEADER.unpack_from(data, pos)
        pos += HEADER.size + length
    return out + [pos]


def log_records(dataset_dir) -> int:
    """Records physically in a data set's log file: a duplicate would be a second record, even though a reopen hides it."""
    return len(record_offsets(dataset_dir / LOG_NAME)) - 1


def fill_disk(path, leave: int):
    """Fill the file system of `path` (a `small_disk`) with a ballast file until about `leave` bytes are free; returns the ballast (delete it to free them)."""
    ballast = path / "ballast"
    st = os.statvfs(path)
    with open(ballast, "wb") as f:
        f.write(bytes(max(st.f_bavail * st.f_frsize - leave, 0)))
    return ballast
