"""The actor's side of durable segment delivery: a disk spool, emptied only by the learner's acks.

`SegmentShipper` owns a spool directory (e.g. ``runs/<run>/spool/<actor>/``). `ship`
encodes a segment, writes it there as one sealed record (`common.durable.seal`: magic,
length, crc32, the encoded segment) atomically (temporary file, fsync, rename, fsync
of the directory) and returns: from then on the segment survives a crash of the
actor. A full disk raises `common.durable.DiskFull` naming the spool. A background
thread sends the spooled segments, oldest first, one at a time (a segment the learner
refuses goes to the back of the line), as the payload of a query on
``lfi/<run>/learner/ingest/<actor id>`` and deletes a file only after a reply that decodes
as an ack with ``durable`` set for that very segment id. Every file's checksum is checked
when the spool is opened and again before each send: a damaged file is logged as an
error, moved aside as ``.bad`` and never sent. Files written before spool files were
sealed (a bare encoded segment) still load and are sent as they decode. Anything else
(no learner, a timeout, an error reply, an undecodable reply) is retried with
exponential back-off (`ShipperSettings`), logged once per change of state rather than
once per try; when no learner is there the thread waits for one to appear rather
than for the back-off, and while the learner says its disk is full it tries once
every `ShipperSettings.disk_full_wait_s`, keeping everything in the spool. A new
shipper on an old spool re-sends what an earlier run left behind; the learner acks
re-sent segments as duplicates, so delivery is at least once and storage exactly
once. The actor's loop::

    with SegmentShipper(session, run, run_dir / "spool" / actor_id, actor_id=actor_id) as shipper:
        for segment in segments:
            shipper.ship(segment)                  # returns after the fsync, never waits for the learner
        shipper.wait_empty(timeout=60.0)           # end of an iteration: all acked?
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import logging
import os
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common import keys
from common.codec import CodecError, decode_ack, decode_segment, encode_segment
from common.durable import DISK_FULL_REPLY, ChecksumError, disk_full_at, fsync_dir, is_sealed, seal, unseal, write_synced
from common.segment import Segment

log = logging.getLogger(__name__)

SPOOL_SUFFIX = ".seg"
BAD_SUFFIX = ".bad"
TMP_SUFFIX = ".tmp"
LOCK_NAME = ".lock"


@dataclass
class ShipperSettings:
    """How the actor ships segments to the learner."""

    timeout_s: float = 10.0
    """How long one ingest query waits for the learner's ack (the learner acks after its fsync, between training steps)."""
    backoff_initial_s: float = 0.1
    """Wait before the first retry of a segment that was not acked."""
    backoff_max_s: float = 5.0
    """Cap of the doubling wait between retries."""
    disk_full_wait_s: float = 30.0
    """Wait between tries while the learner says its disk is full, s (the spool keeps everything meanwhile)."""

    def __post_init__(self):
        if not (self.timeout_s > 0 and 0 < self.backoff_initial_s <= self.backoff_max_s and self.disk_full_wait_s > 0):
            raise ValueError(f"shipper settings need timeout_s > 0, 0 < backoff_initial_s <= backoff_max_s and disk_full_wait_s > 0: {self}")


@dataclass
class ShipperCounters:
    """What the shipper has done since it started (a snapshot from `SegmentShipper.counters`)."""

    shipped: int = 0
    """Segments handed to `ship`."""
    resumed: int = 0
    """Segments found in the spool at start (left by an earlier run)."""
    sent: int = 0
    """Ingest queries sent, retries included."""
    acked: int = 0
    """Segments the learner acknowledged as durable, their spool files deleted."""
    retries: int = 0
    """Tries that did not end in a durable ack (no learner, no reply, timeout, refusal), each followed by a retry."""
    bytes: int = 0
    """Payload bytes sent, retries included."""
    damaged: int = 0
    """Spool files whose checksum failed: moved aside as .bad, never sent."""
    disk_full: int = 0
    """Tries the learner refused because its disk is full (counted in retries too)."""


class SpoolError(RuntimeError):
    """The spool directory cannot be used (locked by another shipper)."""


def spool_name(segment_id: str) -> str:
    """The spool file name of a segment: a hash, since ids hold "/" and arbitrary text."""
    return hashlib.sha256(segment_id.encode("utf-8")).hexdigest()[:40] + SPOOL_SUFFIX


class SegmentShipper:
    """Durable, acknowledged delivery of segments from one actor to the learner.

    Threading: `ship`, `pending`, `wait_empty`, `counters` and `close` may be called
    from any thread (the actor's loop); one background thread does all sending. It
    uses its own querier on the caller's session, which must stay open until `close`.
    """

    def __init__(
        self, session: zenoh.Session, run: str, spool_dir: str | os.PathLike, settings: ShipperSettings | None = None, *, actor_id: str, start: bool = True
    ):
        self.settings = settings or ShipperSettings()
        self.actor_id = actor_id
        self.key = keys.learner_ingest(run, actor_id)  # the learner takes only this actor's own segments here
        self.spool_dir = Path(spool_dir)
        self._session = session
        self.spool_dir.mkdir(parents=True, exist_ok=True)
        self._lock_fd = _lock_spool(self.spool_dir)
        self._cond = threading.Condition()
        self._pending: OrderedDict[str, Path] = OrderedDict()  # segment id -> spool file, oldest first
        self._counters = ShipperCounters()
        self._stop = threading.Event()
        self._cancel = zenoh.CancellationToken()
        self._thread: threading.Thread | None = None
        self._closed = False
        try:
            self._resume()
            self._querier = session.declare_querier(
                self.key,
                timeout=self.settings.timeout_s,
                # A dropped query would only cost a timeout, but a whole one: never drop.
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
        except BaseException:
            os.close(self._lock_fd)
            raise
        if start:
            self.start()

    # -- the actor's side -------------------------------------------------------------------
    def ship(self, segment: Segment) -> str:
        """Spool ``segment`` durably and return its id; the thread delivers it later.

        Raises `CodecError` for a segment that does not encode (nothing is spooled),
        ValueError for another actor's segment (its key is this actor's),
        `common.durable.DiskFull` if there is no room for it, OSError if the disk
        refuses the write otherwise (nothing is spooled in any of these cases).
        """
        if self._closed:
            raise RuntimeError("shipper is closed")
        if segment.actor_id != self.actor_id:
            raise ValueError(f"shipper of {self.actor_id!r} given a segment of {segment.actor_id!r}")
        record = seal(encode_segment(segment))
        path = self.spool_dir / spool_name(segment.segment_id)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}{TMP_SUFFIX}")
        with disk_full_at(self.spool_dir):
            write_synced(tmp, record)
            with self._cond:
                # Under the lock: the thread may be deleting an acked file of the same name.
                os.replace(tmp, path)
                fsync_dir(self.spool_dir)  # the rename itself must survive a crash
                self._pending.setdefault(segment.segment_id, path)
                self._counters.shipped += 1
                self._cond.notify_all()
        log.info("spooled segment %s (%d steps, %d bytes)", segment.segment_id, len(segment.steps), len(record))
        return segment.segment_id

    def pending(self) -> int:
        """Segments spooled and not yet acknowledged."""
        with self._cond:
            return len(self._pending)

    def wait_empty(self, timeout: float | None = None) -> bool:
        """Block until every spooled segment is acknowledged (True) or ``timeout`` seconds pass (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._pending, timeout)

    @property
    def counters(self) -> ShipperCounters:
        with self._cond:
            return dataclasses.replace(self._counters)

    def start(self) -> None:
        if self._thread is None and not self._closed:
            self._thread = threading.Thread(target=self._run, name=f"shipper:{self.spool_dir.name}", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Stop sending (an in-flight query is cancelled) and release the spool; what is not acked stays on disk."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._cancel.cancel()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()
        with contextlib.suppress(zenoh.ZError):  # the session was closed first
            self._querier.undeclare()
        os.close(self._lock_fd)  # releases the flock
        if self._pending:
            log.info("shipper closed with %d segments in %s; the next start re-sends them", len(self._pending), self.spool_dir)

    def __enter__(self) -> SegmentShipper:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- start-up -----------------------------------------------------------------------------
    def _resume(self) -> None:
        for tmp in self.spool_dir.glob(f".*{TMP_SUFFIX}"):
            tmp.unlink(missing_ok=True)  # a ship() a crash cut short: it never returned, so nobody relies on it
        files = sorted(self.spool_dir.glob(f"*{SPOOL_SUFFIX}"), key=lambda p: (p.stat().st_mtime_ns, p.name))
        unsealed = 0
        for path in files:
            try:
                data = path.read_bytes()
                unsealed += not is_sealed(data)
                segment_id = decode_segment(spooled_payload(data)).segment_id
            except ChecksumError as e:
                self._set_aside(path, f"is damaged ({e})")
                self._counters.damaged += 1
                continue
            except (CodecError, OSError) as e:
                # Written by an incompatible version, or unreadable: the learner would refuse
                # it too. Kept aside for a person to look at, not retried forever.
                self._set_aside(path, f"does not decode ({e})")
                continue
            self._pending.setdefault(segment_id, path)
        self._counters.resumed = len(self._pending)
        if unsealed:
            log.info("%d spool files in %s were written without a checksum (an older version); sent as they decode", unsealed, self.spool_dir)
        if self._pending:
            log.info("%d segments left in %s by an earlier run; re-sending them", len(self._pending), self.spool_dir)

    def _set_aside(self, path: Path, why: str) -> None:
        """Move a spool file that must not be sent to ``<name>.bad``, for a person to look at."""
        bad = path.with_suffix(BAD_SUFFIX)
        log.error("spool file %s %s; moved to %s and not sent", path, why, bad.name)
        os.replace(path, bad)

    # -- the sending thread -------------------------------------------------------------------
    def _run(self) -> None:
        backoff = self.settings.backoff_initial_s
        state, failures = "ok", 0
        while not self._stop.is_set():
            with self._cond:
                self._cond.wait_for(lambda: self._pending or self._stop.is_set())
                if self._stop.is_set():
                    break
                segment_id, path = next(iter(self._pending.items()))
            if self._session.is_closed():
                log.error("shipper: the session was closed before the shipper; %d segments stay in %s", self.pending(), self.spool_dir)
                break
            try:
                outcome, detail, size = self._send(segment_id, path)
            except zenoh.ZError as e:
                outcome, detail, size = "zenoh-error", str(e), 0
            except Exception as e:  # never let the thread die with segments in the spool
                log.exception("shipper: unexpected failure sending %r", segment_id)
                outcome, detail, size = "error", f"{type(e).__name__}: {e}", 0
            if self._stop.is_set() and outcome != "acked":
                break  # closing: an unfinished try is neither a failure nor a retry
            with self._cond:
                self._counters.bytes += size
                if outcome == "acked":
                    self._counters.acked += 1
                    self._pending.pop(segment_id, None)
                    self._cond.notify_all()
                elif outcome in ("gone", "damaged"):
                    self._pending.pop(segment_id, None)
                    self._counters.damaged += outcome == "damaged"
                    self._cond.notify_all()
                else:
                    self._counters.retries += 1
                    self._counters.disk_full += outcome == "disk-full"
                    if outcome == "refused" and segment_id in self._pending:
                        # A refusal is about this segment: let the others pass while it waits.
                        self._pending.move_to_end(segment_id)
            if outcome in ("acked", "gone", "damaged"):
                if state != "ok":
                    log.info("shipper: delivering again (after %d failed tries: %s)", failures, state)
                state, failures, backoff = "ok", 0, self.settings.backoff_initial_s
                continue
            failures += 1
            if outcome != state:
                self._say_failing(outcome, detail)
                state = outcome
            if outcome == "disk-full":
                # Space comes back when a person frees it, not in milliseconds: one try per wait.
                self._wait_backoff(self.settings.disk_full_wait_s, waiting_for_learner=False)
                continue
            self._wait_backoff(backoff, waiting_for_learner=outcome == "no-learner")
            backoff = min(2 * backoff, self.settings.backoff_max_s)
        log.debug("shipper thread stopped")

    def _say_failing(self, outcome: str, detail: str) -> None:
        """The one log line of a new kind of failure (the next is logged only when it changes)."""
        if outcome == "disk-full":
            log.error(
                "shipper: the learner's disk is full (%s); %d segments stay in %s, trying again every %.0f s",
                detail,
                self.pending(),
                self.spool_dir,
                self.settings.disk_full_wait_s,
            )
            return
        log.warning(
            "shipper: %s (%s); %d segments spooled, retrying with back-off up to %.1f s",
            _DESCRIBE[outcome],
            detail,
            self.pending(),
            self.settings.backoff_max_s,
        )

    def _send(self, segment_id: str, path: Path) -> tuple[str, str, int]:
        """One try: (outcome, detail, bytes sent)."""
        try:
            payload = spooled_payload(path.read_bytes())
        except FileNotFoundError:
            log.warning("spool file of %r vanished (removed by hand?); forgetting it", segment_id)
            return "gone", "", 0
        except ChecksumError as e:
            # Damaged since the spool was opened: sending it would store the damage as good data.
            with self._cond:
                self._set_aside(path, f"of {segment_id!r} is damaged ({e})")
            return "damaged", str(e), 0
        if not _learner_listening(self._querier):
            # Nobody serves ingest: a query would end at once with no reply.
            return "no-learner", f"no queryable on {self.key}", 0
        with self._cond:
            self._counters.sent += 1
        replies = self._querier.get(payload=payload, cancellation_token=self._cancel)
        outcome, detail = "no-reply", "the learner went away mid-query"
        for reply in replies:
            if reply.ok is not None:
                try:
                    ack = decode_ack(reply.ok.payload.to_bytes())
                except CodecError as e:
                    outcome, detail = "bad-reply", str(e)
                    continue
                if ack.segment_id != segment_id:
                    outcome, detail = "bad-reply", f"ack for {ack.segment_id!r}, sent {segment_id!r}"
                elif not ack.durable:
                    outcome, detail = "refused", ack.reason or "ack not durable"
                else:
                    with self._cond:
                        # A ship() of the same id between our read and now rewrote the same bytes
                        # (ids are deterministic), so the file may go.
                        path.unlink(missing_ok=True)
                    return "acked", "", len(payload)
            elif reply.err is not None:
                text = _text(reply.err.payload)
                # An error with no replier is Zenoh's own: the query timed out.
                if reply.replier_id is None:
                    outcome, detail = "timeout", text
                elif text.startswith(DISK_FULL_REPLY):
                    outcome, detail = "disk-full", text.removeprefix(DISK_FULL_REPLY)
                else:
                    outcome, detail = "refused", text
        return outcome, detail, len(payload)

    def _wait_backoff(self, delay: float, waiting_for_learner: bool) -> None:
        """Sleep ``delay`` s, or less if closed, or if a learner appears while none was there."""
        deadline = time.monotonic() + delay
        while not self._stop.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return
            # Polling the matching status is cheap; a matching listener would need a
            # callback on a Zenoh thread for one bit.
            self._stop.wait(min(left, 0.02 if waiting_for_learner else left))
            if waiting_for_learner and _learner_listening(self._querier):
                return


def spooled_payload(data: bytes) -> bytes:
    """The encoded segment a spool file holds: a sealed record's checked payload, or (an older
    spool's file, before files were sealed) the bytes as they are; `ChecksumError` if damaged."""
    return unseal(data) if is_sealed(data) else data


def _learner_listening(querier: zenoh.Querier) -> bool:
    """Whether a queryable (the learner's ingest) matches the querier's key."""
    # zenoh 1.10's stub types matching_status as a bool; at run time it is a MatchingStatus.
    return bool(querier.matching_status.matching)  # type: ignore[attr-defined]


_DESCRIBE = {
    "no-learner": "no learner is serving ingest",
    "no-reply": "no reply from the learner",
    "timeout": "the learner did not ack in time",
    "refused": "the learner refused a segment",
    "bad-reply": "the learner's reply is not a valid ack",
    "zenoh-error": "zenoh refused the query",
    "disk-full": "the learner's disk is full",
    "error": "sending failed",
}


def _text(payload: zenoh.ZBytes) -> str:
    return payload.to_bytes()[:300].decode("utf-8", "replace")


def _lock_spool(path: Path) -> int:
    fd = os.open(path / LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise SpoolError(f"spool {path} is in use by another shipper") from None
    return fd
