"""The learner's checkpoints: durable renames, a digest per file, the newest few kept, and a clear error for every way resuming could go wrong."""

import logging
import os
import subprocess
import threading
import time

import pytest
import torch

from common.durable import DiskFull
from factories import fill_disk
from services.learner.checkpoints import LATEST, CheckpointError, checkpoints, load_latest, save_checkpoint, verify_checkpoints
from services.learner.run import append_metrics, read_metrics
from services.learner.service import until_room
from services.learner.settings import LearnerSettings


def state(version: int, size: int = 1000) -> dict:
    return {"model": {"w": torch.full((size,), float(version))}, "version": version, "policy": "subgoal"}


def test_the_newest_three_are_kept_and_latest_points_at_the_newest(tmp_path):
    for v in range(6):
        save_checkpoint(tmp_path, v, state(v), keep=3)
    assert [v for v, _ in checkpoints(tmp_path)] == [3, 4, 5]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [LATEST] + [f"learner-v{v}.pt" for v in (3, 4, 5)] + [f"learner-v{v}.pt.sha256" for v in (3, 4, 5)]
    )
    assert os.readlink(tmp_path / LATEST) == "learner-v5.pt"
    assert load_latest(tmp_path)["version"] == 5
    check = subprocess.run(["sha256sum", "-c", "learner-v4.pt.sha256"], cwd=tmp_path, capture_output=True, text=True)
    assert check.returncode == 0 and check.stdout.strip() == "learner-v4.pt: OK"  # the digests are sha256sum's


def test_every_rename_is_followed_by_an_fsync_of_the_folder(tmp_path, monkeypatch):
    events = []
    real_replace, real_fsync = os.replace, os.fsync
    monkeypatch.setattr(os, "replace", lambda a, b: events.append(("rename", os.path.basename(b))) or real_replace(a, b))
    monkeypatch.setattr(os, "fsync", lambda fd: events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))) or real_fsync(fd))
    save_checkpoint(tmp_path, 0, state(0), keep=3)
    renames = [i for i, (kind, _) in enumerate(events) if kind == "rename"]
    assert [events[i][1] for i in renames] == ["learner-v0.pt.sha256", "learner-v0.pt", LATEST]
    assert all(events[i + 1] == ("fsync", str(tmp_path)) for i in renames)


def test_a_dangling_latest_is_an_error_that_names_the_way_back(tmp_path):
    for v in range(3):
        save_checkpoint(tmp_path, v, state(v), keep=3)
    (tmp_path / "learner-v2.pt").unlink()
    with pytest.raises(CheckpointError, match=r"latest.pt points to learner-v2.pt, which does not exist; .*version 1: `ln -sfn learner-v1.pt"):
        load_latest(tmp_path)
    (tmp_path / LATEST).unlink()
    with pytest.raises(CheckpointError, match="latest.pt is missing, yet .* holds 2 checkpoints"):
        load_latest(tmp_path)
    os.symlink("learner-v1.pt", tmp_path / LATEST)  # what the error says to do
    assert load_latest(tmp_path)["version"] == 1
    assert load_latest(tmp_path / "never-written") is None  # no checkpoint at all is no error


def test_a_damaged_checkpoint_is_refused_and_named(tmp_path):
    for v in range(2):
        save_checkpoint(tmp_path, v, state(v), keep=3)
    path = tmp_path / "learner-v1.pt"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01  # torch.load itself would not notice a flipped bit in a tensor
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="learner-v1.pt: damaged: sha256 .*version 0"):
        load_latest(tmp_path)
    damage, notes = verify_checkpoints(tmp_path)
    assert len(damage) == 1 and damage[0].startswith(f"{path}: damaged: sha256")
    assert notes == [f"{tmp_path}: 2 checkpoints, the newest version 1"]


def test_a_checkpoint_from_before_digests_loads_unverified(tmp_path, caplog):
    torch.save(state(7), tmp_path / "learner-v7.pt")
    os.symlink("learner-v7.pt", tmp_path / LATEST)
    with caplog.at_level(logging.WARNING):
        assert load_latest(tmp_path)["version"] == 7
    assert "has no digest" in caplog.text
    assert verify_checkpoints(tmp_path)[0] == []


def test_a_full_disk_keeps_the_previous_checkpoint_the_latest(small_disk):
    folder = small_disk / "checkpoints"
    save_checkpoint(folder, 0, state(0), keep=3)
    fill_disk(small_disk, leave=20_000)
    with pytest.raises(DiskFull, match=f"^disk full at {folder}"):
        save_checkpoint(folder, 1, state(1, size=50_000), keep=3)  # 200 KB
    assert load_latest(folder)["version"] == 0
    assert sorted(p.name for p in folder.iterdir() if p.name.startswith(".")) == []  # no temporary file left


def test_the_learner_pauses_on_a_full_disk_and_goes_on_when_there_is_room(small_disk, caplog):
    metrics = small_disk / "metrics.jsonl"
    append_metrics(metrics, {"iteration": -1})
    ballast = fill_disk(small_disk, leave=8_000)  # part of the line fits: it must not stay
    pumped, done = [], threading.Event()

    def pump():
        pumped.append(time.monotonic())
        time.sleep(0.01)

    line = {"iteration": 0, "policy_version": 0, "pad": "x" * 20_000}
    worker = threading.Thread(target=lambda: (until_room("the metrics line", append_metrics, metrics, line, wait_s=0.2, pump=pump), done.set()))
    with caplog.at_level(logging.INFO):
        worker.start()
        time.sleep(1.0)
        assert not done.is_set() and len(pumped) >= 20  # paused, still answering the bus
        ballast.unlink()
        worker.join(timeout=5)
    assert done.is_set() and read_metrics(metrics) == [{"iteration": -1}, line]
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and errors[0].startswith(f"disk full at {metrics}") and "there is room again" in caplog.text


def test_checkpoints_kept_is_at_least_one():
    with pytest.raises(ValueError, match="checkpoints_kept must be at least 1"):
        LearnerSettings(checkpoints_kept=0)
