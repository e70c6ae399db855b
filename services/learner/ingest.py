"""The learner's side of durable segment delivery: the ingest queryable, acked only after the fsync.

`IngestServer` declares the queryable on ``lfi/<run>/learner/ingest/*`` (each actor
sends on its own ``ingest/<id>``, the only one the access-control list, common/acl.py,
lets its user query) with a `common.bus.Mailbox`, so Zenoh's threads only enqueue
the queries (and set the loop's wake event: a waiting `serve_pending` sleeps on it rather
than polling); the learner's loop thread calls `serve_pending` between training steps to
hand each payload to the `SegmentStore` (which decodes it once, the validation, writes
the received bytes as they are and fsyncs before it returns) and only then reply with
an ack: ``stored`` for a new segment, ``duplicate`` for one already held (a re-send
after a lost ack: acked so the actor deletes its spool file, not stored twice). Before
a byte is parsed, a payload must be no bigger than a segment of the data set's shape
can be and within its sender's quota (services/learner/admission.py); once decoded,
the segment must have the data set's shape and be the sender's own. A payload refused
on any of these counts gets an error reply saying why, and is counted and logged
(a line per reason every 10 s at most), never raised; the actor's shipper retries it
later.
Why the loop thread rather than a worker of its own: the store and the sampler are
single-threaded, and the ``on_segment`` hook that indexes new samples can then touch
the sampler without locks; an ack waits at most one training step (tens of ms, far
under the actor's query timeout), and a learner that stalls longer only makes actors
re-send, which the store deduplicates. The learner's loop::

    with SegmentStore(run_dir / "dataset") as store, IngestServer(session, run) as ingest:
        sampler = Sampler.from_store(store)
        while training:
            ingest.serve_pending(store, on_segment=lambda seg, added: added and sampler.add(seg))
            step(sampler.sample_subgoal(64, k=5, rng=rng))
        # waiting for data rather than training: ingest.serve_pending(store, ..., timeout=0.5)
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from common import keys
from common.bus import Mailbox, wait
from common.codec import MAX_MESSAGE_BYTES, CodecError, encode_ack
from common.durable import DISK_FULL_REPLY, DiskFull
from common.logs import Throttled
from common.segment import Segment
from services.learner.admission import DatasetSpec, IngestQuota, SegmentRefused, check_sender
from services.learner.dataset import SegmentStore

log = logging.getLogger(__name__)

OnSegment = Callable[[Segment, bool], object]
"""``on_segment(segment, added)``: called after the ack, with the stored copy; ``added`` False for a duplicate."""


@dataclass
class IngestCounters:
    """What the ingest server has done since it started (a snapshot from `IngestServer.counters`)."""

    received: int = 0
    """Queries taken from the channel."""
    stored: int = 0
    """New segments written to the data set and acked."""
    duplicates: int = 0
    """Segments already in the data set: acked again, not stored."""
    rejected: int = 0
    """Payloads refused with an error reply, for any of the reasons below or none of them (no payload, a bad key)."""
    oversized: int = 0
    """Refused for their size, before they were parsed."""
    over_quota: int = 0
    """Refused because their sender was over its quota (it retries later)."""
    invalid: int = 0
    """Refused because they are not a valid segment message."""
    mismatched: int = 0
    """Valid segments refused: not of the data set's shape, or not their sender's own."""
    failed: int = 0
    """Valid segments the store could not write (an OSError; a full disk is answered "disk full: ..."); the actor retries them."""


class IngestServer:
    """The ``learner/ingest/*`` queryable and the loop-side work of answering it.

    ``capacity`` bounds the queries waiting in the mailbox (past it, Zenoh's receiving
    thread blocks: back-pressure on the actors rather than unbounded memory); ``wake``
    is set as each query lands (the learner's loop shares one with its other queryables);
    ``max_payload`` refuses bigger segments before they are parsed (the store's
    ``admit`` checks their shape, services/learner/admission.py); ``quota``, if given,
    holds each actor to its share.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        *,
        capacity: int = 256,
        max_payload: int = MAX_MESSAGE_BYTES["segment"],
        quota: IngestQuota | None = None,
        wake: threading.Event | None = None,
    ):
        self.run, self.key = run, keys.all_learner_ingest(run)
        self.max_payload, self.quota = max_payload, quota
        self._counters = IngestCounters()
        self._log = Throttled(log)
        self.wake = wake if wake is not None else threading.Event()
        self._inbox = Mailbox(self.wake, capacity)
        # complete=True: this one queryable holds the whole answer for its key.
        self._queryable = session.declare_queryable(self.key, self._inbox.handler, complete=True)
        log.info("serving ingest on %s", self.key)

    @property
    def counters(self) -> IngestCounters:
        return dataclasses.replace(self._counters)

    def serve_pending(self, store: SegmentStore, on_segment: OnSegment | None = None, *, timeout: float = 0.0, max_queries: int | None = None) -> int:
        """Answer the queries waiting now; return how many were handled.

        With ``timeout`` > 0 and none waiting, sleep until ``wake`` is set (a query, or
        anything else sharing the event) or the timeout passes, once: it may return 0
        early, for the caller's loop to look at what else woke it. ``max_queries`` caps
        the work of one call (a training step should not wait behind a burst). An
        exception from ``on_segment`` propagates; its segment is durable and acked by
        then, the queries after it stay queued.
        """
        query = self._inbox.try_recv()
        if query is None and timeout > 0:
            wait(self.wake, timeout)
            query = self._inbox.try_recv()
        handled = 0
        while query is not None:
            handled += 1
            self._counters.received += 1
            with query:  # finalises the query on exit, so the querier stops waiting at once
                result = self._answer(query, store)
            if result is not None and on_segment is not None:
                on_segment(*result)
            if max_queries is not None and handled >= max_queries:
                break
            query = self._inbox.try_recv()
        return handled

    @classmethod
    def for_dataset(cls, session: zenoh.Session, run: str, spec: DatasetSpec, quota: IngestQuota, wake: threading.Event | None = None) -> IngestServer:
        """The learner's server: payloads capped at the largest segment of the data set's shape, each actor held to ``quota``."""
        return cls(session, run, max_payload=spec.max_payload_bytes, quota=quota, wake=wake)

    def _answer(self, query: zenoh.Query, store: SegmentStore) -> tuple[Segment, bool] | None:
        try:
            sender = keys.parse_learner_key(self.run, str(query.key_expr), "ingest")
        except keys.KeyNameError as e:
            self._reject(query, "key", str(e))
            return None
        payload = query.payload
        if payload is None or len(payload) == 0:
            self._reject(query, "empty", f"no payload from {sender}")
            return None
        if len(payload) > self.max_payload:
            # Checked on the ZBytes, before copying it out.
            self._reject(query, "oversized", f"a payload of {len(payload)} bytes from {sender}, over the {self.max_payload}-byte cap")
            return None
        why = None if self.quota is None else self.quota.charge(sender, len(payload))
        if why is not None:
            self._reject(query, "over_quota", why)
            return None
        try:
            # Decoded once (the validation) and stored as the very bytes received; durable (fsynced) when it returns.
            segment, added = store.add_payload(payload.to_bytes(), check=lambda seg: check_sender(seg, sender))
        except SegmentRefused as e:
            self._reject(query, "mismatched", f"from {sender}: {e}")
            return None
        except CodecError as e:
            self._reject(query, "invalid", f"from {sender}: {e}")
            return None
        except DiskFull as e:
            # Its own reply, which actors wait out rather than retry at once; the store logs it once.
            self._counters.failed += 1
            _send(query.reply_err, f"{DISK_FULL_REPLY}{e}"[:500].encode())
            return None
        except OSError as e:
            self._counters.failed += 1
            log.error("could not store a segment: %s; the actor will re-send it", e)
            _send(query.reply_err, f"learner could not store the segment: {e}"[:500].encode())
            return None
        _send(query.reply, query.key_expr, encode_ack(segment.segment_id, stored=added, duplicate=not added))
        if added:
            self._counters.stored += 1
        else:
            self._counters.duplicates += 1
            log.debug("segment %r re-sent; acked as a duplicate", segment.segment_id)
        return segment, added

    def _reject(self, query: zenoh.Query, reason: str, why: str) -> None:
        self._counters.rejected += 1
        if reason in _COUNTED:
            setattr(self._counters, reason, getattr(self._counters, reason) + 1)
        self._log.log(logging.WARNING, reason, "refused a segment (%s): %s", reason.replace("_", " "), why)
        _send(query.reply_err, f"refused: {why}"[:500].encode())

    def close(self) -> None:
        """Undeclare the queryable; queries still queued get an error reply so their senders retry at once."""
        with contextlib.suppress(zenoh.ZError):  # the session was closed first
            self._queryable.undeclare()
        with contextlib.suppress(zenoh.ZError):
            while (query := self._inbox.try_recv()) is not None:
                with query:
                    _send(query.reply_err, b"learner is shutting down")

    def __enter__(self) -> IngestServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_COUNTED = ("oversized", "over_quota", "invalid", "mismatched")
"""Refusal reasons with a counter of their own in `IngestCounters`."""


def _send(reply, *args) -> None:
    """A reply that cannot reach its querier (it timed out, or left) is not the learner's failure."""
    try:
        reply(*args)
    except zenoh.ZError as e:
        log.debug("reply not sent: %s", e)
