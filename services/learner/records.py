"""The data set's two files on disk, and what is wrong with them: the log of segment records and the index of the acknowledged ones.

``<dir>/segments.log`` is a sequence of sealed records (`common.durable.seal`: magic
``LFIS``, payload length, crc32, payload), one per stored segment, its payload the
segment message as received. ``<dir>/segments.idx`` is a sequence of sealed records
with magic ``LFIX``, each an `Entry`: ``STORED`` (the log record at ``offset``, of
``length`` payload bytes and checksum ``crc``, holds segment ``text``), appended and
fsynced after the log record is and before the segment is acknowledged; or ``LOST``
(the ``length`` bytes at ``offset``, whose crc32 is ``crc``, are damage a person
accepted as lost with `lfi dataset repair`, the segments they held listed in
``text``). The index is what tells a torn tail (a write a crash cut short, never
acknowledged, safe to cut) from an acknowledged segment damaged later (never to be
dropped silently): everything before the end of the last acknowledged record is
acknowledged. A log written before the index existed counts every record before its
last whole one as acknowledged.

`scan(log, index)` reads both files' bytes (a ``bytes`` or an ``mmap``) and returns a
`Scan`; it decides nothing, `SegmentStore` and `lfi dataset check` act on it::

    found = scan(mm, index_path.read_bytes())
    for offset, payload in found.records: ...
    refused = [d for d in found.damage if not d.accepted]
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field

from common.codec import MAX_MESSAGE_BYTES
from common.durable import HEADER, RECORD_MAGIC, seal

LOG_NAME = "segments.log"
INDEX_NAME = "segments.idx"
INDEX_MAGIC = b"LFIX"
MAX_RECORD_PAYLOAD = MAX_MESSAGE_BYTES["segment"]
MAX_ENTRY_PAYLOAD = 1 << 20
STORED, LOST = 1, 2
_ENTRY = struct.Struct("<BQQI")
"""kind, offset, length, crc; then the text (a segment id, or the ids lost, one a line) in UTF-8."""


@dataclass(frozen=True)
class Entry:
    """One index record: a stored segment's place in the log, or a stretch accepted as lost."""

    kind: int
    offset: int
    length: int
    crc: int
    text: str

    @property
    def end(self) -> int:
        """Where the log record (STORED) or the lost stretch (LOST) ends."""
        return self.offset + (HEADER.size if self.kind == STORED else 0) + self.length

    def sealed(self) -> bytes:
        return seal(_ENTRY.pack(self.kind, self.offset, self.length, self.crc) + self.text.encode("utf-8"), INDEX_MAGIC)

    @classmethod
    def parse(cls, payload: bytes) -> Entry | None:
        if len(payload) < _ENTRY.size:
            return None
        kind, offset, length, crc = _ENTRY.unpack_from(payload)
        try:
            text = payload[_ENTRY.size :].decode("utf-8")
        except UnicodeDecodeError:
            return None
        return cls(kind, offset, length, crc, text) if kind in (STORED, LOST) else None


def stored_entry(offset: int, payload: bytes, segment_id: str) -> Entry:
    return Entry(STORED, offset, len(payload), zlib.crc32(payload), segment_id)


@dataclass
class Damage:
    """A stretch of the log before the end of the acknowledged records that holds no whole, valid record."""

    offset: int
    end: int
    why: str
    ids: list[str]
    """The acknowledged segments the index places there (empty: unknown, a log from before the index)."""
    crc: int
    """crc32 of the stretch's bytes as found, so an accepted loss is this very damage, not a later one."""
    accepted: bool = False
    """A person accepted it as lost (a LOST entry of the index matches it)."""

    def describe(self) -> str:
        held = f"acknowledged segment{'s' if len(self.ids) > 1 else ''} {', '.join(map(repr, self.ids))}" if self.ids else "acknowledged data"
        state = "accepted as lost" if self.accepted else "unreadable"
        return f"damaged record at offset {self.offset} ({self.why}): {self.end - self.offset} bytes, {held} {state}"

    def lost_entry(self) -> Entry:
        return Entry(LOST, self.offset, self.end - self.offset, self.crc, "\n".join(self.ids))


@dataclass
class Scan:
    """What the log and the index hold."""

    records: list[tuple[int, bytes]] = field(default_factory=list)
    """(offset, payload) of every whole, valid log record, in order."""
    damage: list[Damage] = field(default_factory=list)
    torn_at: int | None = None
    """Where a torn tail of the log starts (None: none); bytes past every acknowledged record."""
    torn_why: str = ""
    entries: list[Entry] = field(default_factory=list)
    """The index's valid entries."""
    index_problems: list[str] = field(default_factory=list)
    """Damage or a torn tail in the index, or entries the log contradicts: the index should be rebuilt."""
    earlier_losses: list[Entry] = field(default_factory=list)
    """LOST entries that match no damage found now (the log's end, cut after the loss was accepted)."""
    unindexed: list[int] = field(default_factory=list)
    """Offsets of valid log records without a STORED entry (fsynced, the index entry not yet written)."""
    index_torn: str | None = None
    """The index's torn last entry, if any (a crash between a record and its entry, or a write going on)."""
    has_index: bool = False

    @property
    def acknowledged_end(self) -> int:
        """Everything before this offset of the log was acknowledged."""
        # A LOST entry's stretch counts too: an accepted loss at the end is never cut as a torn tail.
        ends = [e.end for e in self.entries] + [pos + HEADER.size + len(p) for pos, p in self.records]
        return max(ends, default=0)


def record_at(buf, pos: int, size: int, magic: bytes = RECORD_MAGIC, cap: int = MAX_RECORD_PAYLOAD) -> tuple[bytes | None, str]:
    """The payload of a whole, valid record at ``pos``, or None and why not."""
    if size - pos < HEADER.size:
        return None, f"{size - pos} bytes, shorter than a header"
    found, length, crc = HEADER.unpack_from(buf, pos)
    if found != magic:
        return None, "bad magic"
    if length > cap:
        return None, f"length {length} over the cap"
    start = pos + HEADER.size
    if start + length > size:
        return None, f"length {length} runs past the end of the file"
    payload = bytes(buf[start : start + length])
    if zlib.crc32(payload) != crc:
        return None, "checksum mismatch"
    return payload, ""


def next_record(buf, start: int, size: int, magic: bytes = RECORD_MAGIC, cap: int = MAX_RECORD_PAYLOAD) -> int | None:
    """The first offset at or after ``start`` where a valid record begins."""
    while True:
        pos = buf.find(magic, start, size)
        if pos < 0:
            return None
        if record_at(buf, pos, size, magic, cap)[0] is not None:
            return pos
        start = pos + 1


def read_records(buf, magic: bytes = RECORD_MAGIC, cap: int = MAX_RECORD_PAYLOAD) -> tuple[list[tuple[int, bytes]], list[tuple[int, int, str]]]:
    """(offset, payload) of the valid records, and (start, end, why) of each stretch between them holding none."""
    size, pos = len(buf), 0
    records, bad = [], []
    while pos < size:
        payload, why = record_at(buf, pos, size, magic, cap)
        if payload is not None:
            records.append((pos, payload))
            pos += HEADER.size + len(payload)
            continue
        nxt = next_record(buf, pos + 1, size, magic, cap)
        end = size if nxt is None else nxt
        bad.append((pos, end, why))
        pos = end
    return records, bad


def scan(log, index: bytes | None) -> Scan:
    """Read the log (bytes or mmap) against its index (None: no index file)."""
    found = Scan(has_index=index is not None)
    found.records, bad = read_records(log)
    if index is not None:
        _read_index(found, index)
    acknowledged = found.acknowledged_end
    lost = {(e.offset, e.length, e.crc): e for e in found.entries if e.kind == LOST}
    stored = [e for e in found.entries if e.kind == STORED]
    for start, end, why in bad:
        if start >= acknowledged:
            found.torn_at, found.torn_why = start, why
            continue
        ids = [e.text for e in stored if start <= e.offset < end]
        found.damage.append(Damage(start, end, why, ids, zlib.crc32(log[start:end])))
    if acknowledged > len(log):
        # The index places acknowledged records past the end of the log: the file lost its end.
        missing = f"the log ends at {len(log)}, acknowledged records run to {acknowledged}"
        last = found.damage[-1] if found.damage and found.damage[-1].end == len(log) else None
        if last is None:
            found.damage.append(Damage(len(log), len(log), missing, [e.text for e in stored if e.end > len(log)], 0))
        else:
            last.why, last.ids = f"{last.why}; {missing}", [e.text for e in stored if e.end > last.offset]
    for d in found.damage:
        accepted = lost.pop((d.offset, d.end - d.offset, d.crc), None)
        if accepted is not None:
            d.accepted, d.ids = True, d.ids or [i for i in accepted.text.split("\n") if i]
    found.earlier_losses = list(lost.values())
    _match_index(found)
    return found


def _read_index(found: Scan, index: bytes) -> None:
    records, bad = read_records(index, INDEX_MAGIC, MAX_ENTRY_PAYLOAD)
    for pos, payload in records:
        entry = Entry.parse(payload)
        if entry is None:
            found.index_problems.append(f"index entry at offset {pos} passes its checksum but is not an entry")
        else:
            found.entries.append(entry)
    for start, end, why in bad:
        line = f"index {'torn tail' if end == len(index) else 'damaged'} at offset {start} ({why}): {end - start} bytes"
        if end == len(index):
            found.index_torn = line  # an entry a crash cut short (its record was not acknowledged yet)
        else:
            found.index_problems.append(line)


def _match_index(found: Scan) -> None:
    """Note valid records the index lacks, and entries that contradict the log."""
    at = dict(found.records)
    damaged = [(d.offset, d.end) for d in found.damage]
    indexed = set()
    for e in found.entries:
        if e.kind != STORED:
            continue
        payload = at.get(e.offset)
        if payload is not None and (len(payload), zlib.crc32(payload)) == (e.length, e.crc):
            indexed.add(e.offset)
        elif payload is not None:
            found.index_problems.append(f"index entry for {e.text!r} names the record at offset {e.offset}, which holds other bytes")
        elif not any(start <= e.offset < end for start, end in damaged):
            found.index_problems.append(f"index entry for {e.text!r} names offset {e.offset}, where no record starts")
    found.unindexed = [pos for pos in at if pos not in indexed]
