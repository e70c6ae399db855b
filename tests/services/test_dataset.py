"""The learner's data set (durability, dedup, torn writes cut, damage of acknowledged segments refused and named) and its sampler."""

import dataclasses
import errno
import logging
import os
import struct
import zlib

import msgpack
import numpy as np
import pytest

from common.codec import CodecError, encode_segment
from common.durable import DiskFull
from common.segment import Segment
from factories import STACK, H, W, fill_disk, make_segment, record_offsets
from services.learner.dataset import HEADER, LOG_NAME, MAGIC, DatasetError, NothingToSample, Sampler, SegmentStore, StoreDamaged, negative_radius, too_close
from services.learner.records import INDEX_NAME


def fill(path, n: int) -> list[Segment]:
    segs = [make_segment(i) for i in range(n)]
    with SegmentStore(path) as store:
        assert all(store.add(s) for s in segs)
    return segs


# -- the store --------------------------------------------------------------------------


def test_fifty_segments_survive_a_reopen(tmp_path):
    segs = fill(tmp_path / "ds", 50)
    with SegmentStore(tmp_path / "ds") as store:
        assert len(store) == 50
        assert store.ids() == [s.segment_id for s in segs]
        assert all(store.get(s.segment_id).equals(s) for s in segs)
        assert [s.segment_id for s in store.segments()] == store.ids()
        assert store.n_labelled() == sum(s.n_labelled for s in segs)
        assert store.n_steps() == 500
    assert (tmp_path / "ds" / LOG_NAME).stat().st_size == sum(HEADER.size + len(encode_segment(s)) for s in segs)


def test_duplicates_are_refused_and_not_written(tmp_path, caplog):
    seg = make_segment(0)
    with SegmentStore(tmp_path) as store:
        assert store.add(seg) is True
        size = (tmp_path / LOG_NAME).stat().st_size
        with caplog.at_level(logging.WARNING, logger="services.learner"):
            assert store.add(seg) is False
            # (only the store's own records: a thread another test left may log meanwhile)
            assert [r for r in caplog.records if r.name.startswith("services.learner") and r.levelno >= logging.WARNING] == []
            assert store.add(make_segment(0, seed=99)) is False  # the id decides, not the content
            assert "re-sent with different content" in caplog.text
        assert (tmp_path / LOG_NAME).stat().st_size == size and len(store) == 1
    with SegmentStore(tmp_path) as store:
        assert store.add(seg) is False and len(store) == 1


def test_a_received_payload_is_stored_as_its_very_bytes(tmp_path):
    """The log keeps what the actor sent, even laid out unlike our encoder would (keys in another order)."""
    canonical = encode_segment(make_segment(0))
    reordered = msgpack.packb(dict(reversed(msgpack.unpackb(canonical).items())), use_bin_type=True)
    assert reordered != canonical
    with SegmentStore(tmp_path) as store:
        seg, added = store.add_payload(reordered)
        assert added and seg.equals(make_segment(0)) and store.get(seg.segment_id) is seg
        assert not seg.frames.flags.writeable and np.shares_memory(seg.frames, np.frombuffer(reordered, np.uint8))
        again, added = store.add_payload(canonical)
        assert not added and again is seg
        with pytest.raises(CodecError, match="not a valid msgpack"):
            store.add_payload(canonical[:-3])
    data = (tmp_path / LOG_NAME).read_bytes()
    assert data == HEADER.pack(MAGIC, len(reordered), zlib.crc32(reordered)) + reordered
    with SegmentStore(tmp_path) as store:
        assert store.ids() == [seg.segment_id] and store.get(seg.segment_id).equals(seg)


def test_invalid_segment_is_refused_and_nothing_written(tmp_path):
    bad = make_segment(0)
    bad.speed[2] = np.inf
    with SegmentStore(tmp_path) as store:
        with pytest.raises(CodecError, match="speed has non-finite"):
            store.add(bad)
        assert len(store) == 0 and (tmp_path / LOG_NAME).stat().st_size == 0


def torn_write(log_path, seg: Segment, keep: int) -> bytes:
    """What a crash mid-`add` leaves: the first `keep` bytes of seg's record after the log's end, and no index entry."""
    record = HEADER.pack(MAGIC, len(payload := encode_segment(seg)), zlib.crc32(payload)) + payload
    with open(log_path, "ab") as f:
        f.write(record[:keep])
    return record


@pytest.mark.parametrize("cut", ["mid_payload", "mid_header", "zeros_appended"])
def test_torn_tail_is_cut_and_later_appends_survive(tmp_path, caplog, cut):
    segs = fill(tmp_path, 4)
    log_path = tmp_path / LOG_NAME
    size = log_path.stat().st_size
    if cut == "mid_payload":
        torn_write(log_path, make_segment(4), HEADER.size + 40)
    elif cut == "mid_header":
        torn_write(log_path, make_segment(4), 7)
    else:  # some file systems leave zeros where a crash cut a write short
        with open(log_path, "ab") as f:
            f.write(bytes(300))
    with caplog.at_level(logging.WARNING), SegmentStore(tmp_path) as store:
        assert store.ids() == [s.segment_id for s in segs]
        assert log_path.stat().st_size == size
        assert f"torn tail at offset {size}" in caplog.text and "never acknowledged, cut" in caplog.text
        new = make_segment(77)
        assert store.add(new)
    caplog.clear()
    with caplog.at_level(logging.WARNING), SegmentStore(tmp_path) as store:
        assert store.ids() == [s.segment_id for s in segs] + [new.segment_id]
        assert store.get(new.segment_id).equals(new)
        assert caplog.text == ""


def test_a_record_whose_index_entry_a_crash_kept_out_is_kept_and_indexed(tmp_path, caplog):
    segs = fill(tmp_path, 3)
    index = tmp_path / INDEX_NAME
    entries = index.read_bytes()
    torn_write(tmp_path / LOG_NAME, make_segment(3), 10**9)  # the whole record, fsynced; the crash came before its entry
    with SegmentStore(tmp_path) as store:
        assert store.ids() == [s.segment_id for s in segs] + [make_segment(3).segment_id]
    assert index.stat().st_size > len(entries) and index.read_bytes().startswith(entries)
    index.write_bytes(index.read_bytes()[:-9])  # and a crash in the middle of an entry
    with caplog.at_level(logging.WARNING), SegmentStore(tmp_path) as store:
        assert len(store) == 4 and "index rebuilt from the log (4 entries)" in caplog.text
    assert index.read_bytes()[: len(entries)] == entries


def flip(path, at: int, where: str) -> None:
    data = bytearray(path.read_bytes())
    if where == "crc":
        data[at + 12] ^= 0xFF
    elif where == "payload":
        data[at + HEADER.size + 100] ^= 0x01
    elif where == "length":
        struct.pack_into("<Q", data, at + 4, 10**6)  # runs past the end
    else:
        data[at : at + 4] = b"XXXX"
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("record", [2, 4])
@pytest.mark.parametrize("where", ["crc", "payload", "length", "magic"])
def test_a_damaged_acknowledged_record_stops_the_learner_and_is_named(tmp_path, where, record):
    """Record 4 is the last: before the index, damage there read as a torn tail and was cut silently."""
    segs = fill(tmp_path, 5)
    log_path = tmp_path / LOG_NAME
    at = record_offsets(log_path)[record]
    flip(log_path, at, where)
    before = (log_path.read_bytes(), (tmp_path / INDEX_NAME).read_bytes())
    for _ in range(2):  # refused on every open, nothing changed on disk
        with pytest.raises(StoreDamaged, match=f"damaged record at offset {at} .*acknowledged segment '{segs[record].segment_id}' unreadable") as refused:
            SegmentStore(tmp_path)
        assert [d.ids for d in refused.value.damage] == [[segs[record].segment_id]]
        assert "lfi dataset repair" in str(refused.value)
        assert (log_path.read_bytes(), (tmp_path / INDEX_NAME).read_bytes()) == before
    with SegmentStore(tmp_path, read_only=True) as store:  # export and check still read the rest
        assert store.ids() == [s.segment_id for i, s in enumerate(segs) if i != record]
        assert [d.ids for d in store.damage] == [[segs[record].segment_id]] and not store.damage[0].accepted


def test_an_accepted_loss_is_recorded_reported_and_only_that_damage_is_accepted(tmp_path, caplog):
    segs = fill(tmp_path, 5)
    log_path = tmp_path / LOG_NAME
    offsets = record_offsets(log_path)
    flip(log_path, offsets[1], "payload")
    with SegmentStore(tmp_path, accept_loss=True) as store:
        assert len(store) == 4 and store.damage[0].ids == [segs[1].segment_id]
    log_bytes = log_path.read_bytes()
    with caplog.at_level(logging.WARNING), SegmentStore(tmp_path) as store:  # the learner starts now
        assert store.ids() == [s.segment_id for i, s in enumerate(segs) if i != 1]
        assert f"damaged record at offset {offsets[1]}" in caplog.text and "accepted as lost" in caplog.text
        assert store.add(make_segment(9))
    assert log_path.read_bytes()[: len(log_bytes)] == log_bytes  # the damaged bytes stay in place
    flip(log_path, offsets[3], "crc")  # new damage is not covered by the old acceptance
    with pytest.raises(StoreDamaged, match=f"offset {offsets[3]}") as refused:
        SegmentStore(tmp_path)
    assert [d.ids for d in refused.value.damage] == [[segs[3].segment_id]]


def test_a_log_cut_short_after_the_acknowledgement_is_refused(tmp_path, caplog):
    segs = fill(tmp_path, 4)
    log_path = tmp_path / LOG_NAME
    offsets = record_offsets(log_path)
    log_path.write_bytes(log_path.read_bytes()[: offsets[2] + HEADER.size + 3])
    with pytest.raises(StoreDamaged, match="the log ends at") as refused:
        SegmentStore(tmp_path)
    assert refused.value.damage[0].ids == [segs[2].segment_id, segs[3].segment_id]
    SegmentStore(tmp_path, accept_loss=True).close()
    with caplog.at_level(logging.WARNING), SegmentStore(tmp_path) as store:
        assert store.ids() == [s.segment_id for s in segs[:2]] and log_path.stat().st_size == offsets[2] + HEADER.size + 3  # left in place
        why = f"length {len(encode_segment(segs[2]))} runs past the end of the file"
        lost = f"acknowledged segments {segs[2].segment_id!r}, {segs[3].segment_id!r} accepted as lost"
        assert store.problems == [f"damaged record at offset {offsets[2]} ({why}): 19 bytes, {lost}"]
        assert store.add(segs[3])  # nothing is appended into the accepted stretch
    assert log_path.stat().st_size == offsets[2] + HEADER.size + 3 + HEADER.size + len(encode_segment(segs[3]))


def test_an_accepted_loss_of_the_last_record_is_not_cut_as_a_torn_tail(tmp_path):
    segs = fill(tmp_path, 3)
    log_path = tmp_path / LOG_NAME
    flip(log_path, record_offsets(log_path)[2], "payload")
    size = log_path.stat().st_size
    SegmentStore(tmp_path, accept_loss=True).close()
    for _ in range(2):
        with SegmentStore(tmp_path) as store:
            assert len(store) == 2 and log_path.stat().st_size == size
            assert store.damage[0].accepted and store.damage[0].ids == [segs[2].segment_id]


def test_a_store_from_before_the_index_opens_and_gets_one(tmp_path, caplog):
    segs = fill(tmp_path, 5)
    (tmp_path / INDEX_NAME).unlink()
    with caplog.at_level(logging.WARNING), SegmentStore(tmp_path) as store:
        assert store.ids() == [s.segment_id for s in segs] and "index rebuilt from the log (5 entries)" in caplog.text
    assert (tmp_path / INDEX_NAME).stat().st_size == sum(1 for _ in range(5)) * (HEADER.size + 21) + sum(len(s.segment_id) for s in segs)
    (tmp_path / INDEX_NAME).unlink()
    flip(tmp_path / LOG_NAME, record_offsets(tmp_path / LOG_NAME)[2], "payload")
    with pytest.raises(StoreDamaged, match="acknowledged data unreadable"):  # a middle record was acknowledged: its successor was written after
        SegmentStore(tmp_path)


def test_a_damaged_index_is_rebuilt_and_nothing_is_lost(tmp_path, caplog):
    segs = fill(tmp_path, 5)
    index = tmp_path / INDEX_NAME
    good = index.read_bytes()
    flip(index, len(good) // 2, "payload")  # an entry's bytes, whichever it is
    with caplog.at_level(logging.WARNING), SegmentStore(tmp_path) as store:
        assert store.ids() == [s.segment_id for s in segs]
        assert "index rebuilt from the log (5 entries)" in caplog.text
    assert index.read_bytes() == good


def test_add_fsyncs_the_record_then_the_index_entry_before_it_returns(tmp_path, monkeypatch):
    with SegmentStore(tmp_path) as store:
        synced = []
        real = os.fsync
        monkeypatch.setattr(os, "fsync", lambda fd: synced.append(os.readlink(f"/proc/self/fd/{fd}")) or real(fd))
        assert store.add(make_segment(0))
        assert [os.path.basename(p) for p in synced] == [LOG_NAME, INDEX_NAME]
        assert not store.add(make_segment(0)) and len(synced) == 2  # a duplicate writes nothing


def big_segment(i: int) -> Segment:
    return make_segment(i, n=5, hw=(60, 60))  # about 25 KB


def test_a_full_disk_refuses_segments_leaves_nothing_behind_and_says_so_once(small_disk, caplog):
    ballast = fill_disk(small_disk, leave=100_000)
    stored = []
    with caplog.at_level(logging.INFO), SegmentStore(small_disk / "ds") as store:
        for i in range(10):
            try:
                store.add(big_segment(i))
                stored.append(big_segment(i).segment_id)
            except DiskFull as e:
                assert str(e).startswith(f"disk full at {small_disk / 'ds'}")
        assert 1 <= len(stored) <= 5, "the disk holds a few of them, not all ten"
        assert caplog.text.count("disk full at") == 1  # one error, not one per segment
        assert (small_disk / "ds" / LOG_NAME).stat().st_size == sum(HEADER.size + len(encode_segment(big_segment(i))) for i in range(len(stored)))
        ballast.unlink()
        assert store.add(big_segment(10)) and "there is room again" in caplog.text
    with SegmentStore(small_disk / "ds") as store:
        assert store.ids() == [*stored, big_segment(10).segment_id] and store.problems == []


@pytest.mark.parametrize("failing", [1, 2])
def test_a_write_refused_for_space_is_cut_back_in_both_files(tmp_path, monkeypatch, failing):
    """Fault injection at the write (no mount needed): the log's write (1) or the index's (2) hits ENOSPC."""
    with SegmentStore(tmp_path) as store:
        store.add(make_segment(0))
        sizes = ((tmp_path / LOG_NAME).stat().st_size, (tmp_path / INDEX_NAME).stat().st_size)
        calls, real = [], os.pwrite

        def pwrite(fd, data, offset):
            calls.append(fd)
            if len(calls) == failing:
                real(fd, bytes(data)[:10], offset)  # part of it went to disk first
                raise OSError(errno.ENOSPC, "No space left on device")
            return real(fd, data, offset)

        monkeypatch.setattr(os, "pwrite", pwrite)
        with pytest.raises(DiskFull, match=f"disk full at {tmp_path / (LOG_NAME if failing == 1 else INDEX_NAME)}"):
            store.add(make_segment(1))
        assert ((tmp_path / LOG_NAME).stat().st_size, (tmp_path / INDEX_NAME).stat().st_size) == sizes and len(store) == 1
        monkeypatch.setattr(os, "pwrite", real)
        assert store.add(make_segment(1))
    with SegmentStore(tmp_path) as store:
        assert len(store) == 2 and store.problems == [] and store.index_problems == []


def test_checksummed_record_that_does_not_decode_stops_the_open(tmp_path):
    fill(tmp_path, 2)
    payload = b"\x81\xa1v\x63"  # {"v": 99}: valid msgpack, valid crc, not a segment
    with open(tmp_path / LOG_NAME, "ab") as f:
        f.write(HEADER.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload)
    with pytest.raises(DatasetError, match="passes its checksum but does not decode"):
        SegmentStore(tmp_path)


def test_one_writer_at_a_time(tmp_path):
    with SegmentStore(tmp_path), pytest.raises(DatasetError, match="open for writing elsewhere"):
        SegmentStore(tmp_path)
    SegmentStore(tmp_path).close()


# -- the sampler ------------------------------------------------------------------------


def test_branched_batches_are_labelled_steps_with_their_labels():
    segs = [make_segment(i, n=12) for i in range(6)]
    sampler = Sampler(segs)
    eligible = {(p, t) for p, s in enumerate(segs) for t in np.flatnonzero(s.labelled)}
    assert sampler.n_eligible() == len(eligible)
    b = sampler.sample_branched(4000, np.random.default_rng(0))
    assert b["frames_t"].shape == (4000, STACK, H, W) and b["frames_t"].dtype == np.uint8
    assert b["label_t"].shape == (4000, 2) and b["label_t"].dtype == np.float32
    assert b["speed_t"].dtype == np.float32 and b["command_t"].dtype == np.int64
    drawn = set(zip(b["segment"].tolist(), b["t"].tolist()))
    assert drawn == eligible  # only labelled steps, and (with 4000 draws) all of them
    for j in range(0, 4000, 37):
        s, t = segs[b["segment"][j]], b["t"][j]
        np.testing.assert_array_equal(b["frames_t"][j], s.observation(t))
        assert b["label_t"][j].tolist() == s.label[t].tolist()
        assert b["speed_t"][j] == s.speed[t] and b["command_t"][j] == s.command[t]


def test_draws_are_uniform_over_eligible_steps():
    # One segment with 1 labelled step and one with 9: per step, not per segment.
    segs = [make_segment(0, labelled=[True] + [False] * 9), make_segment(1, labelled=[True] * 9 + [False])]
    b = Sampler(segs).sample_branched(20_000, np.random.default_rng(1))
    counts = np.bincount(b["segment"] * 10 + b["t"], minlength=20)
    eligible = counts[[0] + list(range(10, 19))]
    assert counts.sum() == eligible.sum()
    assert np.all(np.abs(eligible - 2000) < 200)  # ~4.5 sigma


def test_subgoal_batches_keep_t_plus_k_inside_the_segment():
    k = 3
    segs = [make_segment(i, n=10) for i in range(5)]
    segs.append(make_segment(5, labelled=[False] * 8 + [True, True]))  # eligible for branched only
    sampler = Sampler(segs)
    b = sampler.sample_subgoal(3000, k, np.random.default_rng(2))
    eligible = {(p, t) for p, s in enumerate(segs) for t in np.flatnonzero(s.labelled) if t + k < len(s)}
    assert set(zip(b["segment"].tolist(), b["t"].tolist())) == eligible
    assert sampler.n_eligible(k) == len(eligible) < sampler.n_eligible()
    for j in range(0, 3000, 29):
        s, t = segs[b["segment"][j]], b["t"][j]
        assert t + k < len(s)
        np.testing.assert_array_equal(b["frames_t"][j], s.observation(t))
        np.testing.assert_array_equal(b["frames_tk"][j], s.observation(t + k))
        assert b["speed_tk"][j] == s.speed[t + k] and b["label_t"][j].tolist() == s.label[t].tolist()
        r = segs[b["r_segment"][j]]
        np.testing.assert_array_equal(b["frames_r"][j], r.observation(b["r_t"][j]))
        assert b["speed_r"][j] == r.speed[b["r_t"][j]]
    # r ranges over every step of the data set, labelled or not.
    assert len(set(zip(b["r_segment"].tolist(), b["r_t"].tolist()))) == sum(len(s) for s in segs)


def test_sampler_grows_incrementally_and_says_when_nothing_is_eligible(tmp_path):
    rng = np.random.default_rng(3)
    sampler = Sampler()
    with pytest.raises(NothingToSample, match="no labelled steps among 0 segments"):
        sampler.sample_branched(8, rng)
    sampler.add(make_segment(0, labelled=[False] * 8 + [True, True]))
    assert sampler.sample_branched(8, rng)["t"].tolist() != []
    with pytest.raises(NothingToSample, match=r"t \+ 5 inside their segment"):
        sampler.sample_subgoal(8, 5, rng)
    sampler.add(make_segment(1, labelled=[True] + [False] * 9))
    assert sampler.n_eligible(5) == 1 and sampler.n_eligible() == 3
    b = sampler.sample_subgoal(8, 5, rng)
    assert b["segment"].tolist() == [1] * 8 and b["t"].tolist() == [0] * 8
    sampler.add(make_segment(2, labelled=[True] * 10))  # cached index for k = 5 grows too
    assert sampler.n_eligible(5) == 1 + 5 and sampler.n_eligible() == 13
    with pytest.raises(ValueError, match="observations"):
        bad = make_segment(3)
        sampler.add(Segment(**{**bad.__dict__, "stack": 2, "frames": bad.frames[1:]}))
    with pytest.raises(ValueError, match="horizon"):
        sampler.sample_subgoal(8, 0, rng)

    segs = fill(tmp_path, 4)
    with SegmentStore(tmp_path) as store:
        from_store = Sampler.from_store(store)
    assert len(from_store) == 4 and from_store.n_eligible() == sum(s.n_labelled for s in segs)


def _episode(first_steps, n=12, actor="car-0", episode=0):
    """Segments of one episode starting at the given episode steps (they may overlap, as demo segments' look-ahead does)."""
    out = []
    for j, first in enumerate(first_steps):
        seg = make_segment(100 + j + 10 * episode, n=n, labelled=[True] * n)
        out.append(
            dataclasses.replace(
                seg, segment_id=f"{actor}/{episode}/{first}", actor_id=actor, episode=episode, steps=np.arange(first, first + n, dtype=np.int64)
            )
        )
    return out


def _violations(sampler, segs, b, k, radius):
    tk = np.array([segs[p].steps[t + k] for p, t in zip(b["segment"], b["t"])])
    r = np.array([segs[p].steps[t] for p, t in zip(b["r_segment"], b["r_t"])])
    ep = np.array([(segs[p].actor_id, segs[p].episode) for p in b["segment"]])
    r_ep = np.array([(segs[p].actor_id, segs[p].episode) for p in b["r_segment"]])
    same = (ep == r_ep).all(axis=1)
    return int((same & (np.abs(tk - r) <= radius)).sum())


def test_the_triplet_negative_keeps_clear_of_the_sub_goal_and_its_neighbours():
    k = 3
    # Two episodes of car-0, the first cut in overlapping segments (steps 0-11, 10-21, 20-31), and car-1's episode 0.
    segs = _episode([0, 10, 20]) + _episode([0, 12], episode=1) + _episode([0], actor="car-1")
    sampler = Sampler(segs)
    draws = 20_000
    near = sampler.sample_subgoal(draws, k, np.random.default_rng(7))
    assert _violations(sampler, segs, near, k, radius=k) == 0
    # ... while the negatives still come from everywhere else, the same segment included.
    assert len(set(zip(near["r_segment"].tolist(), near["r_t"].tolist()))) == sum(len(s) for s in segs)
    assert np.mean(near["r_segment"] == near["segment"]) > 0.05
    target = sampler.sample_subgoal(draws, k, np.random.default_rng(7), negatives="target")
    assert _violations(sampler, segs, target, k, radius=0) == 0
    assert _violations(sampler, segs, target, k, radius=k) > 0  # the neighbours are allowed there
    # Uniform draws land in the 2k + 1 steps around o_(t+k) (of 72, some stored twice) several percent of the time.
    anywhere = sampler.sample_subgoal(draws, k, np.random.default_rng(7), negatives="any")
    assert _violations(sampler, segs, anywhere, k, radius=k) > 0.02 * draws
    assert _violations(sampler, segs, anywhere, k, radius=0) > 0


def test_too_close_is_same_episode_within_the_radius():
    assert too_close(np.array([0, 0, 0, 1]), np.array([10, 10, 10, 10]), np.array([0, 0, 0, 0]), np.array([7, 13, 14, 10]), 3).tolist() == [
        True,
        True,
        False,
        False,
    ]
    assert negative_radius("near", 5) == 5 and negative_radius("target", 5) == 0 and negative_radius("any", 5) is None


def test_a_data_set_too_small_for_a_far_negative_says_so():
    segs = _episode([0], n=4)  # k = 3: only t = 0 is eligible, and steps 0..3 all lie within 3 of t + k = 3
    with pytest.raises(NothingToSample, match="more than 3 steps"):
        Sampler(segs).sample_subgoal(64, 3, np.random.default_rng(0))


def test_an_emptied_log_is_refused_while_its_index_remembers_acknowledged_segments(tmp_path):
    segs = fill(tmp_path, 3)
    (tmp_path / LOG_NAME).write_bytes(b"")
    with pytest.raises(StoreDamaged, match="the log ends at 0") as refused:
        SegmentStore(tmp_path)
    assert refused.value.damage[0].ids == [s.segment_id for s in segs]
    (tmp_path / LOG_NAME).unlink()  # gone altogether: the same
    with pytest.raises(StoreDamaged, match="the log ends at 0"):
        SegmentStore(tmp_path)
