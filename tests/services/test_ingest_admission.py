"""What the learner admits into its data set: only segments of its shape, from their own actor, within a size
cap checked before parsing and each actor's quota; and a bad record already stored is skipped, never fatal.

The bus tests run the real learner service (`LearnerService`, in this process) over a real router and send
what an outsider would, with nothing but a Zenoh session: a segment of 8x8 frames, one naming another actor,
a 56.9 MB forged segment, and more segments than a quota allows.
"""

import collections
import logging

import numpy as np
import pytest

from common import codec, keys
from common.bus import open_session
from common.codec import decode_ack, encode_segment
from common.model_settings import ModelSettings
from factories import learner_segment, log_records
from services.actor.shipper import SegmentShipper, ShipperSettings
from services.learner.admission import DatasetSpec, IngestQuota, SegmentRefused, check_sender
from services.learner.dataset import SegmentStore
from services.learner.learner import Learner, LearnerSettings
from services.learner.service import LearnerService
from services.learner.settings import ExperimentSettings, IngestSettings, LearnerServiceSettings
from zenoh_helpers import RouterThread, wait_until

RUN = "admission"
SIDE = 36
SPEC = DatasetSpec(stack=4, frame_size=SIDE, n_commands=3, max_steps=3000)


def segment_of(actor: str, i: int = 0, **kw):
    seg = learner_segment(i, **kw)
    seg.actor_id, seg.segment_id = actor, f"{actor}/{seg.episode}/0"
    return seg


# -- the checks alone -------------------------------------------------------------------------


def test_a_segment_must_have_the_data_sets_shape():
    SPEC.check(segment_of("car-0"))
    refusals = {
        "8x8 frames": (learner_segment(0, side=8), "frames of 8x8, the data set's are 36x36"),
        "3 frames per observation": (learner_segment(1, stack=3, side=SIDE), "3 frames per observation, the data set has 4"),
        "too long": (learner_segment(2, n=3001, side=SIDE), "3001 steps, over the 3000"),
    }
    high_command = learner_segment(3, side=SIDE)
    high_command.command = np.full(len(high_command), 3, np.int8)  # a truck's command in a car's data set
    refusals["command 3"] = (high_command, "command 3, the policy has branches for 0..2")
    for what, (seg, why) in refusals.items():
        with pytest.raises(SegmentRefused, match=why):
            SPEC.check(seg)
        assert what


def test_a_segment_must_be_its_senders():
    check_sender(segment_of("car-0"), "car-0")
    with pytest.raises(SegmentRefused, match="names actor 'car-1' but came on the key of 'car-0'"):
        check_sender(segment_of("car-1"), "car-0")
    stolen = segment_of("car-0")
    stolen.segment_id = "car-1/0/0"  # car-1's id: its real segment would be acked as a duplicate and lost
    with pytest.raises(SegmentRefused, match="not one of 'car-0'"):
        check_sender(stolen, "car-0")


def test_the_size_cap_follows_from_the_shape_and_holds_the_largest_real_segment():
    spec = DatasetSpec.of(ModelSettings(), IngestSettings())  # 4 frames of 84x84, 3000 steps
    assert spec.max_payload_bytes == 3003 * 84 * 84 + 56 * 3000 + 4096 == 21_361_264
    longest = segment_of("car-0", n=3000, side=84)
    assert len(encode_segment(longest)) <= spec.max_payload_bytes < 56_900_000


def test_quota_counts_segments_and_bytes_per_actor_over_a_sliding_window():
    now = [0.0]
    quota = IngestQuota(IngestSettings(quota_window_s=60.0, quota_segments=1000, quota_mb=512.0), clock=lambda: now[0])
    assert all(quota.charge("car-0", 100_000) is None for _ in range(1000))
    assert "over quota: car-0 sent 1000 segments in the last 60 s" in quota.charge("car-0", 100_000)
    assert quota.charge("car-1", 100_000) is None  # each actor has its own
    now[0] = 30.0
    assert quota.charge("car-0", 100_000) is not None  # the window still holds all 1000
    now[0] = 60.5
    assert quota.charge("car-0", 100_000) is None and quota.usage("car-0") == (1, 100_000)
    assert quota.charge("car-0", 400_000_000) is None
    assert "over 512 MB" in quota.charge("car-0", 112_000_000)  # 512.1 MB in the window
    assert quota.usage("car-0") == (2, 400_100_000)


# -- the real learner service on the bus --------------------------------------------------------


@pytest.fixture(scope="module")
def router():
    with RouterThread() as r:
        yield r


@pytest.fixture
def learner(router, tmp_path):
    experiment = ExperimentSettings(run=RUN, runs_dir=str(tmp_path), learner=LearnerSettings(threads=1))
    settings = LearnerServiceSettings(experiment=experiment, ingest=IngestSettings(quota_segments=4, quota_window_s=1.0))
    with open_session(router.client_options()) as session:
        service = LearnerService(session, settings)
        yield service
        service.close()


def ask(router, learner, key: str, payload: bytes):
    """One ingest query from a plain session, answered by the learner's loop; the reply."""
    before = learner.ingest.counters.received
    with open_session(router.client_options()) as outsider:
        replies = outsider.get(key, payload=payload, timeout=10)
        assert wait_until(lambda: learner.pump() or learner.ingest.counters.received > before, timeout=10)
        (reply,) = list(replies)
    return reply


def test_the_learner_refuses_the_8x8_segment_another_actors_and_the_forged_giant(router, learner, caplog, monkeypatch):
    key = keys.learner_ingest(RUN, "car-0")
    good = segment_of("car-0", side=84)
    calls = collections.Counter()
    decode = codec._decode
    monkeypatch.setattr(codec, "_decode", lambda kind, data: calls.update([kind]) or decode(kind, data))
    with caplog.at_level(logging.WARNING, logger="services.learner.ingest"):
        reply = ask(router, learner, key, encode_segment(segment_of("car-0", 1, side=8)))
        assert reply.err is not None and b"frames of 8x8, the data set's are 84x84" in reply.err.payload.to_bytes()
        reply = ask(router, learner, key, encode_segment(segment_of("car-1", 2, side=84)))
        assert reply.err is not None and b"came on the key of 'car-0'" in reply.err.payload.to_bytes()
        giant = encode_segment(segment_of("car-0", 3, n=8000, side=84))
        assert abs(len(giant) - 56.9e6) < 0.1e6
        decodes = calls["segment"]
        reply = ask(router, learner, key, giant)
        assert reply.err is not None and b"over the 21361264-byte cap" in reply.err.payload.to_bytes()
        assert calls["segment"] == decodes  # refused before a byte of it was parsed
        reply = ask(router, learner, key, encode_segment(good))
        assert reply.ok is not None and decode_ack(reply.ok.payload.to_bytes()).durable
    c = learner.ingest.counters
    assert (c.received, c.stored, c.rejected, c.mismatched, c.oversized, c.over_quota) == (4, 1, 3, 2, 1, 0)
    assert learner.store.ids() == [good.segment_id]
    assert "frames of 8x8" in caplog.text and "oversized" in caplog.text


def test_an_actor_over_its_quota_is_told_to_retry_and_loses_nothing(router, learner, tmp_path):
    segments = [segment_of("car-0", i, side=84) for i in range(10)]
    fast = ShipperSettings(timeout_s=5.0, backoff_initial_s=0.05, backoff_max_s=0.2)
    with open_session(router.client_options()) as actor, SegmentShipper(actor, RUN, tmp_path / "spool", fast, actor_id="car-0") as shipper:
        for seg in segments:
            shipper.ship(seg)
        assert wait_until(lambda: learner.pump() or shipper.pending() == 0, timeout=30)
        sent = shipper.counters
    c = learner.ingest.counters
    # 4 segments a second: 10 take three windows; every refused one came back and was stored, once.
    assert c.stored == 10 and c.duplicates == 0 and c.over_quota >= 1 and c.rejected == c.over_quota
    assert sent.acked == 10 and sent.retries == c.over_quota
    assert sorted(learner.store.ids()) == sorted(s.segment_id for s in segments)
    assert log_records(learner.run_dir / "dataset") == 10


# -- a bad record already in a store -------------------------------------------------------------


def test_a_stored_8x8_record_is_skipped_and_the_learner_trains(tmp_path, caplog):
    with SegmentStore(tmp_path / "dataset") as store:  # as an older learner stored them, unchecked
        for i in range(3):
            store.add(segment_of("car-0", i, side=SIDE))
        store.add(segment_of("aaa", 9, side=8))  # sorts first: it would set the sampler's shape
    settings = LearnerSettings(policy="subgoal", k=3, batch_size=8, threads=1, model=ModelSettings(frame_size=SIDE))
    # Without the check, what crashed every training step and every restart:
    with SegmentStore(tmp_path / "dataset") as unchecked, pytest.raises(ValueError, match="has observations"):
        Learner(settings, unchecked)
    with caplog.at_level(logging.WARNING), SegmentStore(tmp_path / "dataset", admit=SPEC.check) as store:
        assert len(store) == 3 and len(store.problems) == 1
        assert "does not fit this data set" in caplog.text and "frames of 8x8" in caplog.text
        learner = Learner(settings, store)
        terms = learner.train(3, progress_every=0)
        assert learner.gradient_steps == 3 and np.isfinite(terms["loss"])
    assert log_records(tmp_path / "dataset") == 4  # left in place, not rewritten
