"""`lfi dataset check RUN` names what is damaged in a run's store and fails on it; `lfi dataset repair RUN` accepts a loss."""

import pytest
import torch

from cli_helpers import invoke
from factories import make_segment, record_offsets
from services.learner.checkpoints import save_checkpoint
from services.learner.dataset import HEADER, LOG_NAME, SegmentStore, StoreDamaged
from services.learner.records import INDEX_NAME


def make_run(runs, name="r1", n=6, versions=2):
    run = runs / name
    with SegmentStore(run / "dataset") as store:
        for i in range(n):
            store.add(make_segment(i))
    for v in range(versions):
        save_checkpoint(run / "checkpoints", v, {"w": torch.zeros(10), "version": v}, keep=3)
    return run


def check(runs, name="r1"):
    return invoke(["dataset", "check", name, "--runs-dir", str(runs)])


def flip(path, at):
    data = bytearray(path.read_bytes())
    data[at] ^= 0x01
    path.write_bytes(bytes(data))


def test_a_whole_store_passes(tmp_path):
    make_run(tmp_path)
    result = check(tmp_path)
    assert result.exit_code == 0, result.output
    assert "6 segments, 60 steps" in result.output and "2 checkpoints, the newest version 1" in result.output
    assert result.output.strip().endswith("no damage")


def test_each_kind_of_damage_is_named_and_fails_the_check(tmp_path):
    run = make_run(tmp_path, versions=3)
    log = run / "dataset" / LOG_NAME
    offsets = record_offsets(log)
    flip(log, offsets[1] + HEADER.size + 50)  # a record's payload
    flip(log, offsets[5] + 13)  # the last record's crc: before the index, read as a torn tail
    flip(run / "dataset" / INDEX_NAME, 30)  # the index
    flip(run / "checkpoints" / "learner-v2.pt", 200)
    (run / "checkpoints" / "learner-v1.pt").unlink()
    (run / "checkpoints" / "latest.pt").unlink()
    (run / "checkpoints" / "latest.pt").symlink_to("learner-v1.pt")
    before = log.read_bytes()
    result = check(tmp_path)
    assert result.exit_code == 1
    damaged = [line for line in result.output.splitlines() if line.startswith("damaged: ")]
    assert len(damaged) == 5, result.output
    assert f"offset {offsets[1]}" in damaged[0] and repr(make_segment(1).segment_id) in damaged[0]
    assert f"offset {offsets[5]}" in damaged[1] and repr(make_segment(5).segment_id) in damaged[1]
    assert INDEX_NAME in damaged[2]
    assert "learner-v2.pt: damaged: sha256" in damaged[3]
    assert "latest.pt points to learner-v1.pt, which does not exist" in damaged[4]
    assert f"2 acknowledged segments unreadable: {make_segment(1).segment_id}, {make_segment(5).segment_id}" in result.output
    assert log.read_bytes() == before  # checking changed nothing


def test_repair_accepts_the_loss_and_the_check_passes_after(tmp_path):
    run = make_run(tmp_path)
    log = run / "dataset" / LOG_NAME
    flip(log, record_offsets(log)[3] + HEADER.size + 50)
    assert check(tmp_path).exit_code == 1
    with pytest.raises(StoreDamaged, match=f"`lfi dataset repair r1 --runs-dir {tmp_path}` accepts the loss"):
        SegmentStore(run / "dataset")  # the learner's refusal says what to run
    repaired = invoke(["dataset", "repair", "r1", "--runs-dir", str(tmp_path)])
    assert repaired.exit_code == 0, repaired.output
    assert f"acknowledged segment '{make_segment(3).segment_id}' lost" in repaired.output and "1 damaged stretches recorded as lost" in repaired.output
    after = check(tmp_path)
    assert after.exit_code == 0 and "accepted as lost" in after.output, after.output
    with SegmentStore(run / "dataset") as store:  # the learner starts again
        assert len(store) == 5
    again = invoke(["dataset", "repair", "r1", "--runs-dir", str(tmp_path)])
    assert again.exit_code == 0 and "nothing to repair" in again.output


def test_repair_refuses_while_a_learner_holds_the_store(tmp_path):
    run = make_run(tmp_path)
    with SegmentStore(run / "dataset"):
        result = invoke(["dataset", "repair", "r1", "--runs-dir", str(tmp_path)])
        assert check(tmp_path).exit_code == 0  # the check reads beside it
    assert result.exit_code == 2 and "open for writing elsewhere" in result.output


def test_no_store_and_bad_names_are_errors(tmp_path):
    missing = check(tmp_path, "nothing")
    assert missing.exit_code == 2 and "does not exist" in missing.output
    for name in ("..", ".", "a/b", ""):
        result = check(tmp_path, name)
        assert result.exit_code == 2 and "error: run" in result.output, (name, result.output)


def test_checking_beside_a_learner_that_is_appending_finds_no_damage(tmp_path):
    import threading

    from services.learner.check import check_run

    run = make_run(tmp_path, n=2)
    done = threading.Event()

    def learner():
        with SegmentStore(run / "dataset") as store:
            for i in range(2, 80):
                store.add(make_segment(i))
        done.set()

    writer = threading.Thread(target=learner)
    writer.start()
    reports = []
    while not done.is_set():
        reports.append(check_run(run))
    writer.join()
    assert len(reports) >= 3 and [r.damage for r in reports] == [[]] * len(reports)
    assert check_run(run).segments == 80
