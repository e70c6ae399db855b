"""Durable segment delivery over a real router: the actor's spool and shipper, the learner's ingest server.

Every test checks the one promise of this pair: each shipped segment ends in the
learner's data set exactly once, and leaves the actor's spool only once it is there,
whatever comes and goes in between (no learner yet, a learner restart, a stalled
learner, a re-sent spool, garbage on the ingest key).
"""

import collections
import logging
import os
import shutil
import threading
import time

import pytest
import zenoh

import factories
from common import keys
from common.bus import open_session
from common.codec import CodecError, encode_ack, encode_segment
from common.durable import DiskFull, seal
from factories import fill_disk, log_records, record_offsets
from services.actor.shipper import SPOOL_SUFFIX, SegmentShipper, ShipperSettings, SpoolError, spool_name
from services.learner.dataset import HEADER, LOG_NAME, SegmentStore
from services.learner.ingest import IngestServer
from zenoh_helpers import RouterThread, wait_until

RUN = "ship-test"
ACTOR = "car-0"
"""Every segment here is this actor's: the learner takes on an actor's ingest key only that actor's segments."""
FAST = ShipperSettings(timeout_s=2.0, backoff_initial_s=0.02, backoff_max_s=0.2)


def make_segment(i: int, **kw):
    return factories.make_segment(i, actor=ACTOR, **kw)


def next_query(queryable, timeout: float = 5.0) -> zenoh.Query:
    """The next query on a test's own queryable; fails the test instead of hanging it."""
    box = []
    assert wait_until(lambda: box.append(queryable.try_recv()) or box[-1] is not None, timeout=timeout), "no query arrived"
    return box[-1]


def spooled(spool_dir) -> list:
    return sorted(spool_dir.glob(f"*{SPOOL_SUFFIX}"))


class LearnerLoop:
    """The learner's side as its loop would run it: a store, an ingest server, `serve_pending` on one thread."""

    def __init__(self, session: zenoh.Session, dataset_dir, **server_options):
        self.store = SegmentStore(dataset_dir)
        self.server = IngestServer(session, RUN, **server_options)
        self.seen: list[tuple[str, bool]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-learner")

    def _run(self):
        while not self._stop.is_set():
            self.server.serve_pending(self.store, lambda seg, added: self.seen.append((seg.segment_id, added)), timeout=0.02)

    def start(self) -> "LearnerLoop":
        self._thread.start()
        return self

    def close(self):
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        self.server.close()
        self.store.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


@pytest.fixture(scope="module")
def router():
    with RouterThread() as r:
        yield r


@pytest.fixture
def actor_session(router):
    with open_session(router.client_options()) as s:
        yield s


@pytest.fixture
def learner_session(router):
    with open_session(router.client_options()) as s:
        yield s


def test_twenty_segments_are_stored_exactly_once_and_the_spool_empties(actor_session, learner_session, tmp_path):
    segments = [make_segment(i) for i in range(20)]
    with LearnerLoop(learner_session, tmp_path / "dataset") as learner:
        with SegmentShipper(actor_session, RUN, tmp_path / "spool", FAST, actor_id=ACTOR) as shipper:
            assert wait_until(lambda: shipper._querier.matching_status.matching, timeout=5)
            for seg in segments:
                assert shipper.ship(seg) == seg.segment_id
            assert shipper.wait_empty(timeout=10)
            counters = shipper.counters
        assert learner.store.ids() == [s.segment_id for s in segments]  # in shipping order, too
        assert all(learner.store.get(s.segment_id).equals(s) for s in segments)
        assert learner.seen == [(s.segment_id, True) for s in segments]
        ingest = learner.server.counters
    assert spooled(tmp_path / "spool") == []
    assert (counters.shipped, counters.acked, counters.sent, counters.retries) == (20, 20, 20, 0)
    assert counters.bytes == sum(len(encode_segment(s)) for s in segments)
    assert (ingest.received, ingest.stored, ingest.duplicates, ingest.rejected) == (20, 20, 0, 0)
    assert log_records(tmp_path / "dataset") == 20


def test_a_segment_is_encoded_once_decoded_once_and_stored_as_sent(actor_session, learner_session, tmp_path, monkeypatch):
    """Actor to data set: one encode (the actor's), one decode (the learner's validation), the bytes kept as they came."""
    from common import codec

    segments = [make_segment(i) for i in range(5)]
    sent = [encode_segment(s) for s in segments]
    calls = collections.Counter()
    encode, decode = codec._encode, codec._decode
    monkeypatch.setattr(codec, "_encode", lambda kind, obj: calls.update([f"encode {kind}"]) or encode(kind, obj))
    monkeypatch.setattr(codec, "_decode", lambda kind, data: calls.update([f"decode {kind}"]) or decode(kind, data))
    with LearnerLoop(learner_session, tmp_path / "dataset") as learner:
        with SegmentShipper(actor_session, RUN, tmp_path / "spool", FAST, actor_id=ACTOR) as shipper:
            assert wait_until(lambda: shipper._querier.matching_status.matching, timeout=5)
            for seg in segments:
                shipper.ship(seg)
            assert shipper.wait_empty(timeout=10)
        assert all(learner.store.get(s.segment_id).equals(s) for s in segments)
    assert (calls["encode segment"], calls["decode segment"]) == (5, 5)
    data, offsets = (tmp_path / "dataset" / LOG_NAME).read_bytes(), record_offsets(tmp_path / "dataset" / LOG_NAME)
    assert [data[a + HEADER.size : b] for a, b in zip(offsets, offsets[1:])] == sent


def test_segments_wait_in_the_spool_until_a_learner_appears(actor_session, learner_session, tmp_path):
    segments = [make_segment(i) for i in range(6)]
    with SegmentShipper(actor_session, RUN, tmp_path / "spool", ShipperSettings(backoff_initial_s=0.05, backoff_max_s=5.0), actor_id=ACTOR) as shipper:
        for seg in segments:
            shipper.ship(seg)
        # No queryable: nothing can be acked, and nothing is even sent.
        assert not wait_until(lambda: shipper.pending() < 6, timeout=0.3)
        assert len(spooled(tmp_path / "spool")) == 6
        assert shipper.counters.sent == 0 and shipper.counters.retries >= 1
        # The back-off has grown past a second by now; the learner's arrival cuts it short.
        with LearnerLoop(learner_session, tmp_path / "dataset") as learner:
            assert shipper.wait_empty(timeout=3)
            assert sorted(learner.store.ids()) == sorted(s.segment_id for s in segments)
            assert learner.server.counters.duplicates == 0
    assert spooled(tmp_path / "spool") == []
    assert log_records(tmp_path / "dataset") == 6


def test_a_learner_restart_mid_stream_loses_and_duplicates_nothing(actor_session, learner_session, tmp_path):
    segments = [make_segment(i) for i in range(24)]
    dataset = tmp_path / "dataset"
    with SegmentShipper(actor_session, RUN, tmp_path / "spool", FAST, start=False, actor_id=ACTOR) as shipper:
        for seg in segments[:16]:
            shipper.ship(seg)
        learner = LearnerLoop(learner_session, dataset).start()
        shipper.start()
        assert wait_until(lambda: len(learner.seen) >= 4, timeout=5)
        learner.close()  # mid-stream: queries in flight or queued when it goes
        assert 0 < shipper.pending() < 16 and 4 <= len(learner.seen) < 16
        for seg in segments[16:]:
            shipper.ship(seg)
        with LearnerLoop(learner_session, dataset) as learner:
            assert shipper.wait_empty(timeout=10)
            assert sorted(learner.store.ids()) == sorted(s.segment_id for s in segments)
            assert all(learner.store.get(s.segment_id).equals(s) for s in segments)
    assert spooled(tmp_path / "spool") == []
    assert log_records(dataset) == 24


def test_a_spool_sent_twice_is_stored_once_and_acked_twice(actor_session, learner_session, tmp_path):
    segments = [make_segment(i) for i in range(8)]
    first, second = tmp_path / "spool-a", tmp_path / "spool-b"
    with SegmentShipper(actor_session, RUN, first, start=False, actor_id=ACTOR) as shipper:
        for seg in segments:
            shipper.ship(seg)
    # As if the learner stored these but its acks were lost: an actor with this copy re-sends them.
    shutil.copytree(first, second)
    with LearnerLoop(learner_session, tmp_path / "dataset") as learner:
        with SegmentShipper(actor_session, RUN, first, FAST, actor_id=ACTOR) as a:
            assert a.counters.resumed == 8
            assert a.wait_empty(timeout=10)
        with SegmentShipper(actor_session, RUN, second, FAST, actor_id=ACTOR) as b:
            assert b.counters.resumed == 8
            assert b.wait_empty(timeout=10)
            assert b.counters.acked == 8
        assert wait_until(lambda: len(learner.seen) == 16, timeout=5)  # on_segment runs just after the ack is sent
        ingest = learner.server.counters
        assert sorted(learner.store.ids()) == sorted(s.segment_id for s in segments)
        assert sorted(learner.seen) == sorted([(s.segment_id, True) for s in segments] + [(s.segment_id, False) for s in segments])
    assert (ingest.stored, ingest.duplicates) == (8, 8)
    assert spooled(first) == spooled(second) == []
    assert log_records(tmp_path / "dataset") == 8


def test_a_stalled_learner_makes_the_actor_retry_without_duplicates(actor_session, learner_session, tmp_path):
    seg = make_segment(0)
    store = SegmentStore(tmp_path / "dataset")
    server = IngestServer(learner_session, RUN)
    try:
        settings = ShipperSettings(timeout_s=0.2, backoff_initial_s=0.02, backoff_max_s=0.05)
        with SegmentShipper(actor_session, RUN, tmp_path / "spool", settings, actor_id=ACTOR) as shipper:
            shipper.ship(seg)
            # The learner's loop is busy elsewhere: queries pile up and time out.
            assert wait_until(lambda: shipper.counters.retries >= 2, timeout=5)
            assert shipper.pending() == 1
            assert wait_until(lambda: (server.serve_pending(store, timeout=0.01), shipper.pending() == 0)[1], timeout=5)
        assert store.ids() == [seg.segment_id]
        counters = server.counters
        # The stale queries were stored (once) and acked into the void; a fresh one got the ack.
        assert counters.stored == 1 and counters.duplicates >= 1 and counters.rejected == 0
    finally:
        server.close()
        store.close()
    assert log_records(tmp_path / "dataset") == 1


def test_garbage_on_the_ingest_key_gets_error_replies_and_the_server_keeps_serving(actor_session, learner_session, tmp_path):
    key = keys.learner_ingest(RUN, ACTOR)
    valid = encode_segment(make_segment(1))
    big = encode_segment(make_segment(2, n=40, hw=(32, 32)))
    payloads = {
        "garbage": b"\x00\x01garbage\xff" * 10,
        "truncated": valid[: len(valid) // 2],
        "wrong kind": encode_ack("car-0/0/0", stored=True, duplicate=False),
        "empty": b"",
        "oversized": big,
    }
    with LearnerLoop(learner_session, tmp_path / "dataset", max_payload=len(big) - 1) as learner:
        querier = actor_session.declare_querier(key, timeout=5)
        assert wait_until(lambda: querier.matching_status.matching, timeout=5)
        for what, payload in payloads.items():
            replies = list(actor_session.get(key, payload=payload, timeout=5))
            assert len(replies) == 1 and replies[0].err is not None, what
            assert replies[0].err.payload.to_bytes().startswith(b"refused: "), what
        replies = list(actor_session.get(key, timeout=5))  # no payload at all
        assert replies[0].err is not None
        assert learner.server.counters.rejected == len(payloads) + 1
        # Still serving: a valid segment from a shipper goes through.
        with SegmentShipper(actor_session, RUN, tmp_path / "spool", FAST, actor_id=ACTOR) as shipper:
            shipper.ship(make_segment(1))
            assert shipper.wait_empty(timeout=5)
        counters = learner.server.counters
        assert (counters.received, counters.stored, counters.rejected) == (len(payloads) + 2, 1, len(payloads) + 1)
        assert learner.store.ids() == [make_segment(1).segment_id]
        querier.undeclare()


def test_error_replies_are_retried_and_logged_once(actor_session, learner_session, tmp_path, caplog):
    key = keys.learner_ingest(RUN, ACTOR)
    queryable = learner_session.declare_queryable(key, zenoh.handlers.FifoChannel(64))
    seg = make_segment(3)
    settings = ShipperSettings(timeout_s=2.0, backoff_initial_s=0.01, backoff_max_s=0.02)
    with (
        caplog.at_level("WARNING", logger="services.actor.shipper"),
        SegmentShipper(actor_session, RUN, tmp_path / "spool", settings, actor_id=ACTOR) as shipper,
    ):
        shipper.ship(seg)
        refused = 0
        while refused < 5:  # a learner that refuses everything, then a bad ack, then a good one
            query = next_query(queryable)
            with query:
                query.reply_err(b"disk on fire")
            refused += 1
        with next_query(queryable) as query:
            query.reply(key, encode_ack("someone/else/0", stored=True, duplicate=False))
        with next_query(queryable) as query:
            query.reply(key, encode_ack(seg.segment_id, stored=True, duplicate=False))
        assert shipper.wait_empty(timeout=5)
        counters = shipper.counters
    queryable.undeclare()
    assert (counters.sent, counters.retries, counters.acked) == (7, 6, 1)
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 2, warnings  # one per change of state, not one per try
    assert "disk on fire" in warnings[0] and "someone/else/0" in warnings[1]


def test_a_refused_segment_does_not_hold_up_the_others(actor_session, learner_session, tmp_path):
    from common.codec import decode_segment

    key = keys.learner_ingest(RUN, ACTOR)
    queryable = learner_session.declare_queryable(key, zenoh.handlers.FifoChannel(64))
    poison, *others = [make_segment(i) for i in range(4)]
    settings = ShipperSettings(timeout_s=2.0, backoff_initial_s=0.01, backoff_max_s=0.02)
    with SegmentShipper(actor_session, RUN, tmp_path / "spool", settings, start=False, actor_id=ACTOR) as shipper:
        for seg in [poison, *others]:
            shipper.ship(seg)
        shipper.start()
        acked = []
        while len(acked) < len(others):
            with next_query(queryable) as query:
                seg_id = decode_segment(query.payload.to_bytes()).segment_id
                if seg_id == poison.segment_id:
                    query.reply_err(b"refused: not today")
                else:
                    query.reply(key, encode_ack(seg_id, stored=True, duplicate=False))
                    acked.append(seg_id)
        assert wait_until(lambda: shipper.pending() == 1, timeout=5)
        assert acked == [s.segment_id for s in others]
    queryable.undeclare()
    assert spooled(tmp_path / "spool") == [tmp_path / "spool" / spool_name(poison.segment_id)]


def flip_payload_byte(path, at: int = 100) -> None:
    data = bytearray(path.read_bytes())
    data[HEADER.size + at] ^= 0x01
    path.write_bytes(bytes(data))


def test_a_damaged_spool_file_is_set_aside_and_never_sent(actor_session, learner_session, tmp_path, caplog):
    spool, segs = tmp_path / "spool", [make_segment(i) for i in range(5)]
    with SegmentShipper(actor_session, RUN, spool, FAST, start=False, actor_id=ACTOR) as shipper:
        for seg in segs:
            shipper.ship(seg)
    flip_payload_byte(spool / spool_name(segs[1].segment_id))  # a flipped bit: still decodes, as good-looking data
    (spool / spool_name(segs[2].segment_id)).write_bytes((spool / spool_name(segs[2].segment_id)).read_bytes()[:-7])
    with caplog.at_level(logging.ERROR, logger="services.actor.shipper"), LearnerLoop(learner_session, tmp_path / "dataset") as learner:
        with SegmentShipper(actor_session, RUN, spool, FAST, actor_id=ACTOR) as shipper:
            assert shipper.counters.resumed == 3
            for_later = make_segment(9)
            shipper.ship(for_later)
            flip_payload_byte(spool / spool_name(for_later.segment_id))  # damaged after the start, before its send
            assert shipper.wait_empty(timeout=10)
            counters = shipper.counters
        assert sorted(learner.store.ids()) == sorted(segs[i].segment_id for i in (0, 3, 4))  # resent in spool order: mtimes may tie
    assert (counters.damaged, counters.acked) == (3, 3)  # (a retry or two while the learner is not yet matched is fine)
    assert sorted(p.name for p in spool.glob("*.bad")) == sorted(spool_name(s.segment_id)[:-4] + ".bad" for s in (segs[1], segs[2], for_later))
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 3 and sum("checksum mismatch" in e for e in errors) == 2 and sum("payload bytes, the file holds" in e for e in errors) == 1


def test_spool_files_from_before_checksums_are_still_sent(actor_session, learner_session, tmp_path, caplog):
    spool, segs = tmp_path / "spool", [make_segment(i) for i in range(3)]
    spool.mkdir()
    for seg in segs:
        (spool / spool_name(seg.segment_id)).write_bytes(encode_segment(seg))  # how spool files were written before
    with caplog.at_level(logging.INFO, logger="services.actor.shipper"), LearnerLoop(learner_session, tmp_path / "dataset") as learner:
        with SegmentShipper(actor_session, RUN, spool, FAST, actor_id=ACTOR) as shipper:
            assert shipper.wait_empty(timeout=10)
        assert sorted(learner.store.ids()) == sorted(s.segment_id for s in segs)
    assert "3 spool files" in caplog.text and "without a checksum" in caplog.text


def big_segment(i: int):
    return make_segment(i, n=5, hw=(60, 60))  # about 25 KB


def test_a_learner_with_a_full_disk_makes_actors_wait_not_storm(actor_session, learner_session, small_disk, tmp_path, caplog):
    """The learner's data set on a real 1 MiB file system, filled: a distinct reply, a slow and logged retry, nothing lost."""
    ballast = fill_disk(small_disk, leave=100_000)
    settings = ShipperSettings(timeout_s=2.0, backoff_initial_s=0.02, backoff_max_s=0.1, disk_full_wait_s=0.5)
    segs = [big_segment(i) for i in range(10)]
    with caplog.at_level(logging.INFO), LearnerLoop(learner_session, small_disk / "dataset") as learner:
        with SegmentShipper(actor_session, RUN, tmp_path / "spool", settings, actor_id=ACTOR) as shipper:
            assert wait_until(lambda: shipper._querier.matching_status.matching, timeout=5)
            for seg in segs:
                shipper.ship(seg)
            assert wait_until(lambda: shipper.counters.disk_full >= 1, timeout=10)
            before, stored = shipper.counters.sent, len(learner.store)
            time.sleep(2.0)
            tries = shipper.counters.sent - before
            assert tries <= 2.0 / 0.5 + 1, f"{tries} tries in 2 s: a retry storm"  # the ordinary back-off would make 20
            assert len(spooled(tmp_path / "spool")) == shipper.pending() == 10 - stored
            ballast.unlink()
            assert shipper.wait_empty(timeout=15)
            counters = shipper.counters
        assert sorted(learner.store.ids()) == sorted(s.segment_id for s in segs)
    assert log_records(small_disk / "dataset") == 10 and spooled(tmp_path / "spool") == []
    actor_errors = [r.getMessage() for r in caplog.records if r.name == "services.actor.shipper" and r.levelname == "ERROR"]
    assert len(actor_errors) == 1 and "the learner's disk is full (disk full at" in actor_errors[0]
    assert sum("disk full at" in r.getMessage() for r in caplog.records if r.name == "services.learner.dataset") == 1
    assert counters.retries == counters.disk_full >= 1 and counters.acked == 10


def test_the_actors_own_full_disk_says_where_and_spools_nothing_partial(actor_session, small_disk):
    spool = small_disk / "spool"
    with SegmentShipper(actor_session, RUN, spool, start=False, actor_id=ACTOR) as shipper:
        ballast = fill_disk(small_disk, leave=60_000)
        shipped = 0
        with pytest.raises(DiskFull, match=f"^disk full at {spool} "):
            for i in range(10):
                shipper.ship(big_segment(i))
                shipped += 1
        assert 1 <= shipped <= 3 and shipper.pending() == shipped == len(spooled(spool))
        assert not list(spool.glob(".*.tmp"))
        ballast.unlink()
        shipper.ship(big_segment(shipped))
        assert shipper.pending() == shipped + 1


# -- the spool alone (no learner) -------------------------------------------------------------


def test_the_spool_is_durable_files_named_by_hash(actor_session, tmp_path):
    spool = tmp_path / "spool"
    segs = [make_segment(i) for i in range(3)]
    with SegmentShipper(actor_session, RUN, spool, start=False, actor_id=ACTOR) as shipper:
        for seg in segs:
            shipper.ship(seg)
        shipper.ship(segs[0])  # the same id again: one file, one pending entry
        assert shipper.pending() == 3
        assert shipper.counters.shipped == 4
    assert spooled(spool) == sorted(spool / spool_name(s.segment_id) for s in segs)
    assert (spool / spool_name(segs[1].segment_id)).read_bytes() == seal(encode_segment(segs[1]))  # one checksummed record
    assert not list(spool.glob(".*.tmp"))


def test_start_up_clears_torn_writes_and_sets_bad_files_aside(actor_session, tmp_path):
    spool = tmp_path / "spool"
    with SegmentShipper(actor_session, RUN, spool, start=False, actor_id=ACTOR) as shipper:
        shipper.ship(make_segment(0))
    (spool / ".x.seg.1.2.tmp").write_bytes(b"half a segm")
    (spool / ("0" * 40 + SPOOL_SUFFIX)).write_bytes(b"not a segment")
    with SegmentShipper(actor_session, RUN, spool, start=False, actor_id=ACTOR) as shipper:
        assert shipper.pending() == 1 and shipper.counters.resumed == 1
    assert not list(spool.glob("*.tmp")) and not list(spool.glob(".*.tmp"))
    assert [p.name for p in spool.glob("*.bad")] == ["0" * 40 + ".bad"]


def test_invalid_segments_are_refused_before_spooling(actor_session, tmp_path):
    bad = make_segment(0)
    bad.speed = bad.speed[:-1]  # one step short: does not validate
    with SegmentShipper(actor_session, RUN, tmp_path / "spool", start=False, actor_id=ACTOR) as shipper:
        with pytest.raises(CodecError):
            shipper.ship(bad)
        assert shipper.pending() == 0
    assert spooled(tmp_path / "spool") == []


def test_one_shipper_per_spool(actor_session, tmp_path):
    with SegmentShipper(actor_session, RUN, tmp_path / "spool", start=False, actor_id=ACTOR), pytest.raises(SpoolError):
        SegmentShipper(actor_session, RUN, tmp_path / "spool", start=False, actor_id=ACTOR)
    SegmentShipper(actor_session, RUN, tmp_path / "spool", start=False, actor_id=ACTOR).close()  # released by close


def test_the_actor_command_ends_on_its_own_full_disk_with_the_place_not_a_vehicle_error(router, small_disk, monkeypatch, capsys):
    """The whole chain through `lfi actor`'s drive(): ship() hits ENOSPC in the spool; the message names the disk, not the vehicle."""
    import errno

    import typer

    from common.bus import BusSettings
    from services.actor import cli, service
    from services.actor.settings import ActorServiceSettings

    spool = small_disk / "spool" / "car-0"

    class FullDiskActor:  # stands in for the service: ship() inside the drive raises what the spool gives
        def __init__(self, session, settings):
            self.shipper = SegmentShipper(session, settings.run, spool, start=False, actor_id=settings.actor_id)

        def run(self, stop):
            try:
                fill_disk(small_disk, leave=0)
                self.shipper.ship(big_segment(0))
            finally:
                self.shipper.close()

    monkeypatch.setattr(service, "ActorService", FullDiskActor)
    settings = ActorServiceSettings(run=RUN, bus=BusSettings(connect=[router.endpoint]))
    with pytest.raises(typer.Exit) as ended:
        cli.drive(settings)  # sets up the actor's logging: to stderr
    assert ended.value.exit_code == 1
    errors = [line for line in capsys.readouterr().err.splitlines() if " ERROR " in line]
    assert len(errors) == 1 and f"lfi.actor: disk full at {spool} ({os.strerror(errno.ENOSPC)}): the actor stops" in errors[0]
    assert "cannot drive" not in errors[0]


def test_a_segment_of_another_actor_on_this_actors_key_is_refused_and_not_stored(actor_session, learner_session, tmp_path):
    """The ACL lets each actor query only its own ingest key; what the key cannot say, the learner checks: the sender."""
    with LearnerLoop(learner_session, tmp_path / "dataset") as learner:
        querier = actor_session.declare_querier(keys.learner_ingest(RUN, ACTOR), timeout=5)
        assert wait_until(lambda: querier.matching_status.matching, timeout=5)
        other = factories.make_segment(1, actor="car-1")
        replies = list(querier.get(payload=encode_segment(other)))
        assert [r.err.payload.to_bytes().decode() for r in replies if r.err is not None] == [
            f"refused: from car-0: segment {other.segment_id!r} names actor 'car-1' but came on the key of 'car-0'"
        ]
        counters = learner.server.counters
        assert (counters.rejected, counters.mismatched, counters.stored) == (1, 1, 0)
    with (
        pytest.raises(ValueError, match="shipper of 'car-0' given a segment of 'car-1'"),
        SegmentShipper(actor_session, RUN, tmp_path / "spool", start=False, actor_id=ACTOR) as shipper,
    ):
        shipper.ship(other)
