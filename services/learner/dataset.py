"""The learner's durable data set and the sampler that draws training batches from it.

`SegmentStore` owns ``<dir>/segments.log`` and its index ``<dir>/segments.idx`` (e.g.
``runs/<run>/dataset/``; the format: services/learner/records.py): an append-only log
holding each ingested segment exactly once, its record and its index entry written
and fsynced before `add` returns, so the learner may acknowledge a segment as soon as
`add` does. `Sampler` indexes the stored segments' steps for the two policies' losses
and grows as segments arrive. The learner's loop::

    store = SegmentStore(run_dir / "dataset")      # reloads what earlier runs stored
    sampler = Sampler.from_store(store)
    ...
    segment, added = store.add_payload(payload)    # the bytes received; False: already stored (a resend)
    if added:
        sampler.add(segment)
    reply(encode_ack(segment.segment_id, stored=added, duplicate=not added))
    batch = sampler.sample_subgoal(64, k=5, rng=rng)
"""

from __future__ import annotations

import fcntl
import logging
import mmap
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np

from common.codec import decode_segment, encode_segment
from common.durable import HEADER, DiskFull, disk_full_at, fsync_dir, seal, write_all, write_durably
from common.durable import RECORD_MAGIC as MAGIC
from common.segment import Segment
from services.learner.records import INDEX_NAME, LOG_NAME, LOST, Damage, Scan, scan, stored_entry
from services.learner.sample_classes import class_weights, classify_episode, counts_of
from services.learner.settings import NegativeSampling
from services.learner.weighting import N_CLASSES, Weighting

log = logging.getLogger(__name__)

__all__ = ["HEADER", "LOG_NAME", "MAGIC", "DatasetError", "NothingToSample", "Sampler", "SegmentStore", "StoreDamaged", "negative_radius", "too_close"]


class DatasetError(RuntimeError):
    """The data set cannot be opened or written as asked."""


class StoreDamaged(DatasetError):
    """Acknowledged segments of the data set are unreadable; `damage` says where and which."""

    def __init__(self, message: str, damage: list[Damage]):
        super().__init__(message)
        self.damage = damage


class SegmentStore:
    """Every segment the learner has ingested, once each, durable.

    `add_payload` (or `add`) appends one record to the log and fsyncs it, then one
    entry to the index and fsyncs that, before it returns. Opening scans the log
    against the index (`services.learner.records.scan`). Bytes past the last
    acknowledged record that hold no whole record are a torn tail (a write a crash cut
    short, never acknowledged): the file is truncated there, so the next append starts
    on a record boundary. A damaged record before that (a flipped bit in a payload, a
    crc or a length field: records are found by their magic and trusted by their crc)
    is an acknowledged segment lost, and the open refuses with `StoreDamaged` naming
    each one: the learner does not start on a data set that lost acknowledged data
    until a person has looked (`lfi dataset check RUN`) and accepted the loss
    (`lfi dataset repair RUN`, which is ``accept_loss=True``: each loss is recorded in
    the index, the damaged bytes stay in place, and later opens report it and go on).
    Damage is never rewritten, so opening a data set destroys nothing that could still
    be examined. A record that passes its checksum yet does not decode is no accident
    of storage but an incompatible writer: opening fails with `DatasetError` rather
    than train on a silently smaller data set. An index that is missing (a data set
    from before it), damaged or contradicted by the log is rebuilt from the log.
    ``admit(segment)``, if given, raises ValueError for a segment this data set does not
    take (`services.learner.admission.DatasetSpec.check`: another frame shape, say):
    `add_payload` refuses it, and opening skips a stored one with a line in `problems`
    (stored by a learner that did not check, it would crash every training step),
    leaving its bytes and index entry in place.
    One process writes a data set at a time (an exclusive ``flock``, released by
    `close`). Segments are held in memory, fine for this project's data sets (at most
    ~100k steps). A full disk raises `common.durable.DiskFull` from `add` (logged once
    until a write succeeds again) and leaves nothing of the segment behind.

    ``read_only=True`` opens an existing log for reading (`lfi export`, `lfi dataset
    check`), beside a learner that may still be appending: no lock, nothing truncated
    or written, damage is reported rather than refused, and a record that does not
    decode is skipped like a damaged one instead of failing the open. Either way
    `problems` holds one line per damaged, torn or skipped stretch of the log, in the
    log's order; apart, `damage` holds the damaged acknowledged stretches, `torn_tail`,
    `undecodable` and `accepted_earlier` the other lines, `index_problems` what is
    wrong with the index and `index_torn` a torn last entry.
    """

    def __init__(self, path: str | os.PathLike, read_only: bool = False, accept_loss: bool = False, admit: Callable[[Segment], None] | None = None):
        self.path = Path(path)
        self.admit = admit
        self.log_path = self.path / LOG_NAME
        self.index_path = self.path / INDEX_NAME
        self.read_only = read_only
        self.problems: list[str] = []  # one line per stretch of the log with no usable segment
        self.damage: list[Damage] = []
        self.index_problems: list[str] = []
        self.undecodable: list[str] = []  # read-only: records that pass their checksum and do not decode
        self.torn_tail: str | None = None
        self.index_torn: str | None = None  # an entry a crash (or a write going on now) cut short
        self.accepted_earlier: list[str] = []  # losses accepted before whose bytes are gone (the log cut short)
        self._found_at: list[tuple[int, str]] = []  # (offset, line) of each problem, for `problems` in the log's order
        self._fd: int | None = None
        self._index_fd: int | None = None
        self._index_end = 0
        self._disk_full = False
        if read_only:
            if not self.log_path.is_file():
                raise DatasetError(f"{self.log_path} does not exist: no data set there")
            self._fd = os.open(self.log_path, os.O_RDONLY | os.O_CLOEXEC)
        else:
            self._open_for_writing()
        self._segments: dict[str, Segment] = {}
        self._labelled = 0
        try:
            self._end = self._load(accept_loss)
        except BaseException:
            self.close()
            raise

    def _open_for_writing(self) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        created = not self.log_path.exists()
        self._fd = os.open(self.log_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            self._fd = None
            raise DatasetError(f"{self.log_path} is open for writing elsewhere (another learner, or a store not closed)") from None
        if created:
            fsync_dir(self.path)  # the new file's name must survive a crash too

    # -- reading -------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._segments)

    def __contains__(self, segment_id: str) -> bool:
        return segment_id in self._segments

    def ids(self) -> list[str]:
        """Segment ids in the order they were stored."""
        return list(self._segments)

    def get(self, segment_id: str) -> Segment:
        """The stored segment (arrays read-only); KeyError if it is not stored."""
        return self._segments[segment_id]

    def segments(self) -> Iterator[Segment]:
        """The stored segments in the order they were stored."""
        return iter(list(self._segments.values()))

    def n_labelled(self) -> int:
        """Labelled steps over all segments: the paper's "data samples used"."""
        return self._labelled

    def n_steps(self) -> int:
        return sum(len(s) for s in self._segments.values())

    # -- writing -------------------------------------------------------------------------
    def add(self, seg: Segment) -> bool:
        """Store ``seg`` durably; False (and nothing written) if its id is already stored.

        Raises `common.codec.CodecError` for a segment that does not validate, and
        OSError if the disk refuses the write (then nothing of it remains in the log).
        """
        if self._is_duplicate(seg):
            return False
        return self.add_payload(encode_segment(seg))[1]

    def add_payload(self, payload: bytes, check: Callable[[Segment], None] | None = None) -> tuple[Segment, bool]:
        """Store the segment in ``payload`` (a segment message, as received) durably, as these very bytes.

        Decodes it once, which validates it, and writes ``payload`` unchanged: the log
        holds what the actor sent. Returns the stored segment and whether it is new
        (False: its id was already stored, nothing written). Raises
        `common.codec.CodecError` for a payload that is not a valid segment, whatever
        ValueError ``check`` (its sender, say) or ``admit`` raise for one this data set
        does not take, and OSError if the disk refuses the write (then nothing of it
        remains in the log).
        """
        payload = bytes(payload)  # no copy of bytes; the segment's arrays will be views of it
        seg = decode_segment(payload)  # read-only views of payload: exactly what a reopen gives back
        for refuse in (check, self.admit):
            if refuse is not None:
                refuse(seg)
        if self._is_duplicate(seg):
            return self._segments[seg.segment_id], False
        self._append(payload, seg.segment_id)
        self._remember(seg)
        return seg, True

    def _is_duplicate(self, seg: Segment) -> bool:
        if self._fd is None:
            raise DatasetError(f"{self.log_path}: store is closed")
        if self.read_only:
            raise DatasetError(f"{self.log_path}: store is open read-only")
        stored = self._segments.get(seg.segment_id)
        if stored is None:
            return False
        if not stored.equals(seg):
            # Ids are "<actor>/<episode>/<first step>": a clash with other content means
            # an actor reused episode numbers (a restart?), and its new data is lost.
            log.warning("%s: segment %r re-sent with different content; keeping the stored one", self.log_path, seg.segment_id)
        return True

    def _append(self, payload: bytes, segment_id: str) -> None:
        """The record, fsynced, then its index entry, fsynced: once both are on disk the segment is acknowledged."""
        fd, index_fd = self._fd, self._index_fd
        assert fd is not None and index_fd is not None, "_is_duplicate checked the store is open"
        entry = stored_entry(self._end, payload, segment_id).sealed()
        try:
            with disk_full_at(self.log_path):
                write_all(fd, seal(payload), self._end)
                os.fsync(fd)
            with disk_full_at(self.index_path):
                write_all(index_fd, entry, self._index_end)
                os.fsync(index_fd)
        except BaseException as e:
            # A partial record would be recovered as a torn tail on reopen, but cutting
            # it here keeps appends after a transient failure on record boundaries.
            self._cut_back(fd, self._end, self.log_path)
            self._cut_back(index_fd, self._index_end, self.index_path)
            if isinstance(e, DiskFull) and not self._disk_full:
                log.error("%s: segments are refused until there is room; the actors keep them in their spools", e)
            self._disk_full |= isinstance(e, DiskFull)
            raise
        if self._disk_full:
            log.info("%s: there is room again; storing segments", self.log_path)
            self._disk_full = False
        self._end += HEADER.size + len(payload)
        self._index_end += len(entry)

    @staticmethod
    def _cut_back(fd: int, offset: int, path: Path) -> None:
        try:
            os.ftruncate(fd, offset)
        except OSError:
            log.exception("%s: could not cut a failed write back to offset %d", path, offset)

    def close(self) -> None:
        index_fd = getattr(self, "_index_fd", None)
        if index_fd is not None:
            os.close(index_fd)
            self._index_fd = None
        fd = getattr(self, "_fd", None)  # also from __del__ after a failed __init__
        if fd is not None:
            os.close(fd)  # releases the flock
            self._fd = None

    def __enter__(self) -> SegmentStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        self.close()

    # -- the log -------------------------------------------------------------------------
    def _remember(self, seg: Segment) -> None:
        self._segments[seg.segment_id] = seg
        self._labelled += seg.n_labelled

    def _load(self, accept_loss: bool) -> int:
        """Scan the log and the index into memory; return the offset where the next record goes."""
        fd = self._fd
        assert fd is not None, "__init__ opens the log before it loads it"
        # The index first: a learner appending meanwhile writes a record before its entry,
        # so every entry read here has its record inside the size read after it.
        index = self._read_index()
        size = os.fstat(fd).st_size
        if size == 0:  # mmap refuses an empty file; an index with entries then says what went missing
            found = scan(b"", index)
        else:
            with mmap.mmap(fd, size, access=mmap.ACCESS_READ) as mm:
                found = scan(mm, index)
        self._report(found, accept_loss)
        ids = self._load_records(found)
        self.problems = [line for _, line in sorted(self._found_at)]
        for line in self.problems:
            log.warning("%s: %s", self.log_path, line)
        if not self.read_only:
            if found.torn_at is not None:
                os.ftruncate(fd, found.torn_at)
                os.fsync(fd)
                size = found.torn_at
            self._write_index(found, ids, accept_loss)
        skipped = sum(d.end - d.offset for d in found.damage)
        log.info("%s: %d segments, %d labelled steps%s", self.log_path, len(self), self._labelled, f", {skipped} damaged bytes skipped" if skipped else "")
        return size

    def _read_index(self) -> bytes | None:
        try:
            return self.index_path.read_bytes()
        except FileNotFoundError:
            return None

    def _load_records(self, found: Scan) -> dict[int, str]:
        """Keep each record's segment; the segment id at each offset whose record decodes."""
        ids: dict[int, str] = {}
        for pos, payload in found.records:
            seg = self._load_record(payload, pos)
            if seg is not None:
                ids[pos] = seg.segment_id
        return ids

    def _load_record(self, payload: bytes, pos: int) -> Segment | None:
        """The record's segment, kept; None if it is skipped (read-only, and it does not decode)."""
        try:
            seg = decode_segment(payload)
        except ValueError as e:
            why = f"record at offset {pos} passes its checksum but does not decode ({e})"
            if not self.read_only:
                raise DatasetError(f"{self.log_path}: {why}; was it written by an incompatible version?") from e
            self.undecodable.append(f"{why}: skipped {HEADER.size + len(payload)} bytes")
            self._problem(pos, self.undecodable[-1])
            return None
        if seg.segment_id in self._segments:
            log.warning("%s: segment %r stored twice (offset %d); keeping the first", self.log_path, seg.segment_id, pos)
            return seg
        if self.admit is not None:
            try:
                self.admit(seg)
            except ValueError as e:
                self._problem(pos, f"record at offset {pos} does not fit this data set ({e}): skipped {HEADER.size + len(payload)} bytes")
                return seg  # still the log's record, indexed as it is; only not trained on
        self._remember(seg)
        return seg

    def _report(self, found: Scan, accept_loss: bool) -> None:
        """Say what is wrong; refuse a writable open on damage no person has accepted."""
        self.damage, self.index_problems = found.damage, list(found.index_problems)
        refused = [d for d in found.damage if not d.accepted]
        if refused and not self.read_only and not accept_loss:
            raise StoreDamaged(self._refusal(refused), refused)
        for d in found.damage:
            self._problem(d.offset, d.describe())
        for e in found.earlier_losses:
            self.accepted_earlier.append(
                f"{e.length} bytes at offset {e.offset} accepted as lost earlier (segments: {', '.join(e.text.splitlines()) or 'unknown'})"
            )
            self._problem(e.offset, self.accepted_earlier[-1])
        if found.torn_at is not None:
            state = "left in place" if self.read_only else "cut"
            self.torn_tail = f"torn tail at offset {found.torn_at} ({found.torn_why}): never acknowledged, {state}"
            self._problem(found.torn_at, self.torn_tail)
        self.index_torn = found.index_torn
        for line in found.index_problems + ([found.index_torn] if found.index_torn else []):
            log.warning("%s: %s", self.index_path, line)

    def _refusal(self, refused: list[Damage]) -> str:
        """The error: what is damaged, and the commands that show it and accept the loss (for runs/<run>/dataset)."""
        run, runs_dir = self.path.parent.name, self.path.parent.parent
        args = "RUN" if self.path.name != "dataset" else run + ("" if runs_dir == Path("runs") else f" --runs-dir {runs_dir}")
        where = f": `lfi dataset check {args}` lists it, `lfi dataset repair {args}` accepts the loss"
        stretches = f"{len(refused)} damaged stretch{'es' if len(refused) > 1 else ''}"
        return (
            f"{self.log_path}: {stretches} of acknowledged segments: {'; '.join(d.describe() for d in refused)}. The learner does not start "
            f"on a data set that lost acknowledged segments until a person has accepted the loss (the bytes stay in place){where}"
        )

    def _write_index(self, found: Scan, ids: dict[int, str], accept_loss: bool) -> None:
        """Bring the index up to date with the log: rebuilt whole, or only the missing entries appended."""
        lost = [d.lost_entry() for d in found.damage if not d.accepted] if accept_loss else []
        missing = [pos for pos in found.unindexed if pos in ids]
        if not found.has_index or found.index_problems or found.index_torn or lost:
            kept = [e for e in found.entries if e.kind == LOST]  # a person's decisions
            entries = kept + lost + [stored_entry(pos, payload, ids[pos]) for pos, payload in found.records if pos in ids]
            write_durably(self.index_path, b"".join(e.sealed() for e in entries))
            if found.has_index or found.records:
                log.warning("%s: index rebuilt from the log (%d entries)", self.index_path, len(entries))
            for entry in lost:
                log.warning("%s: %d bytes at offset %d recorded as lost (segments: %s)", self.log_path, entry.length, entry.offset, entry.text or "unknown")
            missing = []
        self._index_fd = os.open(self.index_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        self._index_end = os.fstat(self._index_fd).st_size
        if missing:  # records fsynced whose entries a crash kept from the index: never acknowledged, kept all the same
            payloads = dict(found.records)
            data = b"".join(stored_entry(pos, payloads[pos], ids[pos]).sealed() for pos in missing)
            write_all(self._index_fd, data, self._index_end)
            os.fsync(self._index_fd)
            self._index_end += len(data)

    def _problem(self, offset: int, line: str) -> None:
        self._found_at.append((offset, line))


# -- sampling ------------------------------------------------------------------------------


class NothingToSample(ValueError):
    """No step of the data set is eligible for the batch asked for."""


MAX_NEGATIVE_REDRAWS = 100
"""Rejection rounds before a batch's negatives are declared impossible to draw."""


def negative_radius(negatives: NegativeSampling | str, k: int) -> int | None:
    """How many episode steps around t + k o_r must stay clear of (None: no exclusion)."""
    return {NegativeSampling.NEAR: k, NegativeSampling.TARGET: 0, NegativeSampling.ANY: None}[NegativeSampling(negatives)]


def too_close(target_episode: np.ndarray, target_step: np.ndarray, r_episode: np.ndarray, r_step: np.ndarray, radius: int) -> np.ndarray:
    """Where o_r is o_{t+k} or one of its neighbours: the same episode, within `radius` steps."""
    return (target_episode == r_episode) & (np.abs(target_step - r_step) <= radius)


class _Column:
    """An array of rows (int64 scalars by default) that grows by appending, amortised O(1) per row."""

    def __init__(self, dtype=np.int64, row: tuple[int, ...] = ()):
        self._buf = np.empty((1024, *row), dtype=dtype)
        self._n = 0

    def extend(self, values) -> None:
        values = np.asarray(values, dtype=self._buf.dtype).reshape(-1, *self._buf.shape[1:])
        need = self._n + len(values)
        if need > len(self._buf):
            grown = np.empty((max(need, 2 * len(self._buf)), *self._buf.shape[1:]), dtype=self._buf.dtype)
            grown[: self._n] = self._buf[: self._n]
            self._buf = grown
        self._buf[self._n : need] = values
        self._n = need

    def __len__(self) -> int:
        return self._n

    @property
    def values(self) -> np.ndarray:
        return self._buf[: self._n]


class Sampler:
    """Uniform batches over the eligible (segment, t) of a growing set of segments.

    For the branched policy a step t is eligible when it is labelled; for the sub-goal
    policy with horizon k, when it is labelled and t + k is a step of the same
    segment (a segment's look-ahead exists for this). The random frame r of the
    triplet loss is any step of any segment, labelled or not. Batches are drawn with
    replacement; all segments must share one observation shape [stack, H, W]. Given a
    `Weighting`, each eligible step is drawn with a probability in proportion to its
    class's weight (`services.learner.sample_classes`); without one, or with a uniform
    one, every eligible step is equally likely and the draws are those of before.
    """

    def __init__(self, segments: Iterable[Segment] = ()):
        self._segments: list[Segment] = []
        self._shape: tuple[int, int, int] | None = None
        self._starts = _Column()  # first global step index of each segment, for r
        self._episodes = _Column()  # the (actor, episode) of each segment, numbered
        self._first_steps = _Column()  # the episode step of each segment's step 0
        self._episode_ids: dict[tuple[str, int], int] = {}
        self._n_steps = 0
        # Every step's scalars end to end, by global step index, so a batch gathers them
        # in one indexing each. Frames stay in their segments: a copy would double the
        # data set's memory, and a frame stack is one contiguous slice to copy anyway.
        self._speed, self._command, self._label = _Column(np.float32), _Column(np.int64), _Column(np.float32, (2,))
        self._class = _Column(np.int8)  # every step's `SampleClass` (or UNLABELLED), kept current per episode
        self._members: dict[int, list[int]] = {}  # episode number -> positions of its segments
        self._weighted: dict[tuple[int, str], tuple[np.ndarray, np.ndarray] | None] = {}  # (k, weighting) -> per-index weight, its cumsum
        self._eligible: dict[int, tuple[_Column, _Column]] = {}  # k -> (segment position, t)
        for seg in segments:
            self._append(seg)
        for members in self._members.values():
            self._classify(members)  # once per episode, not once per segment

    @classmethod
    def from_store(cls, store: SegmentStore) -> Sampler:
        return cls(store.segments())

    def __len__(self) -> int:
        return len(self._segments)

    def add(self, seg: Segment) -> None:
        self._classify(self._append(seg))

    def _append(self, seg: Segment) -> list[int]:
        """Index a segment's steps; returns the positions of its episode's segments, whose classes are now stale."""
        shape = (seg.stack, *seg.frames.shape[1:])
        if self._shape is None:
            self._shape = shape
        elif shape != self._shape:
            raise ValueError(f"segment {seg.segment_id!r} has observations {list(shape)}, the data set {list(self._shape)}")
        position = len(self._segments)
        self._segments.append(seg)
        self._starts.extend([self._n_steps])
        self._episodes.extend([self._episode_ids.setdefault((seg.actor_id, seg.episode), len(self._episode_ids))])
        self._first_steps.extend([int(seg.steps[0])])
        self._n_steps += len(seg)
        self._speed.extend(seg.speed)
        self._command.extend(seg.command)
        self._label.extend(seg.label)
        self._class.extend(np.zeros(len(seg)))
        members = self._members.setdefault(int(self._episodes.values[position]), [])
        members.append(position)
        self._weighted.clear()
        for k, (pos, t) in self._eligible.items():
            ts = _eligible_steps(seg, k)
            pos.extend(np.full(ts.size, position))
            t.extend(ts)
        return members

    def _classify(self, members: list[int]) -> None:
        """(Re)derive the classes of one episode's steps: a later segment can make earlier steps pre-intervention."""
        starts = self._starts.values
        for position, classes in zip(members, classify_episode([self._segments[p] for p in members])):
            self._class.values[starts[position] : starts[position] + len(classes)] = classes

    def class_counts(self, k: int = 0) -> np.ndarray:
        """How many eligible (segment, t) of horizon k each `SampleClass` has."""
        pos, t = self._index(k)
        return counts_of(self._class.values[self._starts.values[pos.values] + t.values])

    def n_eligible(self, k: int = 0) -> int:
        """How many (segment, t) a batch with horizon k draws from (k = 0: the branched policy's)."""
        return len(self._index(k)[1])

    def steer_variance(self) -> float:
        """The variance of the steering labels of the labelled steps (0 with fewer than two)."""
        labelled = np.concatenate([seg.label[seg.labelled, 0] for seg in self._segments]) if self._segments else np.empty(0)
        return float(labelled.var()) if labelled.size > 1 else 0.0

    def sample_branched(self, batch: int, rng: np.random.Generator, balance: float = 0.0, weighting: Weighting | None = None) -> dict[str, np.ndarray]:
        """A batch for the branched policy.

        frames_t uint8 [B, S, H, W], speed_t float32 [B], command_t int64 [B],
        label_t float32 [B, 2]; segment, t int64 [B] say where each sample came from
        (the segment's position in insertion order, and its step index in it).
        `balance`: the share of the batch drawn with every command present equally likely;
        `weighting`: how likely each sample class is (see the class docstring).
        """
        return self._branched_at(*self._draw(batch, 0, rng, balance, weighting))

    def sample_subgoal(
        self,
        batch: int,
        k: int,
        rng: np.random.Generator,
        negatives: NegativeSampling | str = NegativeSampling.NEAR,
        balance: float = 0.0,
        weighting: Weighting | None = None,
    ) -> dict[str, np.ndarray]:
        """`sample_branched`'s arrays for t with t + k in the segment, plus o_{t+k} and a random o_r.

        Adds frames_tk, speed_tk (step t + k of the same segment), frames_r, speed_r
        (a step drawn uniformly from the steps of all segments that `negatives` allows)
        and r_segment, r_t.
        """
        if not _is_int(k) or k < 1:
            raise ValueError(f"sub-goal horizon k must be an integer >= 1, got {k!r}")
        pos, t = self._draw(batch, k, rng, balance, weighting)
        out = self._branched_at(pos, t)
        out.update(self._gather(pos, t + k, "tk"))
        r_pos, r_t = self._draw_negatives(pos, t + k, rng, negative_radius(negatives, k))
        out.update(self._gather(r_pos, r_t, "r"))
        out["r_segment"], out["r_t"] = r_pos, r_t
        return out

    def _draw_negatives(self, pos: np.ndarray, tk: np.ndarray, rng: np.random.Generator, radius: int | None) -> tuple[np.ndarray, np.ndarray]:
        """(segment position, t) of each o_r: uniform over all steps, redrawn where `too_close` to o_{t+k}."""
        starts, episodes, firsts = self._starts.values, self._episodes.values, self._first_steps.values
        g = rng.integers(0, self._n_steps, size=len(pos))
        for _ in range(MAX_NEGATIVE_REDRAWS):
            r_pos = np.searchsorted(starts, g, side="right") - 1
            r_t = g - starts[r_pos]
            if radius is None:
                return r_pos, r_t
            bad = too_close(episodes[pos], firsts[pos] + tk, episodes[r_pos], firsts[r_pos] + r_t, radius)
            if not bad.any():
                return r_pos, r_t
            g[bad] = rng.integers(0, self._n_steps, size=int(bad.sum()))
        raise NothingToSample(
            f"no step of the data set ({self._n_steps} steps) lies more than {radius} steps from o_(t+k) for the triplet's negative; negatives='any' allows any"
        )

    def _branched_at(self, pos: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
        out = self._gather(pos, t, "t")
        step = self._starts.values[pos] + t
        out["command_t"] = self._command.values[step]
        out["label_t"] = self._label.values[step]
        out["segment"], out["t"] = np.asarray(pos, dtype=np.int64), np.asarray(t, dtype=np.int64)
        return out

    def _index(self, k: int) -> tuple[_Column, _Column]:
        if k not in self._eligible:
            pos, t = _Column(), _Column()
            for position, seg in enumerate(self._segments):
                ts = _eligible_steps(seg, k)
                pos.extend(np.full(ts.size, position))
                t.extend(ts)
            self._eligible[k] = (pos, t)
        return self._eligible[k]

    def _draw(self, batch: int, k: int, rng: np.random.Generator, balance: float = 0.0, weighting: Weighting | None = None) -> tuple[np.ndarray, np.ndarray]:
        if not _is_int(batch) or batch < 1:
            raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
        pos, t = self._index(k)
        if len(t) == 0:
            need = "labelled steps" if k == 0 else f"labelled steps t with t + {k} inside their segment"
            raise NothingToSample(f"no {need} among {len(self._segments)} segments ({self._n_steps} steps)")
        balanced = int(round(balance * batch))
        weighted = None if weighting is None else self._weights(k, weighting)
        if weighted is None:
            j = rng.integers(0, len(t), size=batch - balanced)
            if balanced:
                j = np.concatenate([j, self._balanced(pos.values, t.values, balanced, rng)])
            return pos.values[j], t.values[j]
        weight, cumulative = weighted
        j = _draw_weighted(cumulative, batch - balanced, rng)
        if balanced:
            j = np.concatenate([j, self._balanced_weighted(pos.values, t.values, weight, balanced, rng)])
        return pos.values[j], t.values[j]

    def _weights(self, k: int, weighting: Weighting) -> tuple[np.ndarray, np.ndarray] | None:
        """Each eligible index's weight under `weighting` for the data set as it is, and their running sum; None where
        every eligible step weighs the same (iteration 0's demonstrations, one class): then the draws are the
        unweighted ones, so behaviour cloning is the same whatever the weighting and versions 0 pair across modes."""
        key = (k, weighting.name)
        if key not in self._weighted:
            pos, t = self._index(k)
            classes = self._class.values[self._starts.values[pos.values] + t.values].astype(np.int64)
            counts = np.bincount(classes, minlength=N_CLASSES)
            per_class = class_weights(weighting, counts)
            weight = per_class[classes]
            self._weighted[key] = None if np.ptp(per_class[counts > 0]) == 0 else (weight, np.cumsum(weight))
        return self._weighted[key]

    def _balanced(self, pos: np.ndarray, t: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """`n` indices into the eligible (pos, t): a command drawn uniformly among those present, then one of its steps."""
        commands = self._command.values[self._starts.values[pos] + t]
        present, counts = np.unique(commands, return_counts=True)
        which = rng.integers(0, len(present), size=n)
        order = np.argsort(commands, kind="stable")  # the eligible indices grouped by command, in the order of `present`
        firsts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        return order[firsts[which] + (rng.random(n) * counts[which]).astype(np.int64)]

    def _balanced_weighted(self, pos: np.ndarray, t: np.ndarray, weight: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
        """`_balanced` with each command's steps drawn in proportion to their weights (commands whose steps all weigh 0 left out)."""
        commands = self._command.values[self._starts.values[pos] + t]
        present = [c for c in np.unique(commands) if weight[commands == c].sum() > 0]
        which = rng.integers(0, len(present), size=n)
        out = np.empty(n, dtype=np.int64)
        for i, c in enumerate(present):
            rows = np.flatnonzero(which == i)
            if rows.size:
                members = np.flatnonzero(commands == c)
                out[rows] = members[_draw_weighted(np.cumsum(weight[members]), rows.size, rng)]
        return out

    def _gather(self, pos: np.ndarray, t: np.ndarray, suffix: str) -> dict[str, np.ndarray]:
        assert self._shape is not None, "sampling needs a segment, which sets the shape"
        s, h, w = self._shape
        frames = np.empty((len(pos), s, h, w), dtype=np.uint8)
        for b, (p, i) in enumerate(zip(pos.tolist(), t.tolist())):
            frames[b] = self._segments[p].observation(i)
        return {f"frames_{suffix}": frames, f"speed_{suffix}": self._speed.values[self._starts.values[pos] + t]}


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _draw_weighted(cumulative: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """`n` indices drawn with replacement, each in proportion to its weight (`cumulative`: the weights' running sum)."""
    return np.minimum(np.searchsorted(cumulative, rng.random(n) * cumulative[-1], side="right"), len(cumulative) - 1)


def _eligible_steps(seg: Segment, k: int) -> np.ndarray:
    """Labelled t of ``seg`` with t + k still a step of it."""
    return np.flatnonzero(seg.labelled[: max(len(seg) - k, 0)])
