"""Making a write survive a crash and a damaged byte show: what the spool, the data set and the checkpoints share.

A *sealed record* is ``magic (4 bytes) | payload length, u64 LE | crc32 of the
payload, u32 LE | payload``: the data set's log is a sequence of them, a spool file
is one, the data set's index is a log of small ones. `seal` makes one, `unseal` checks
one and returns its payload or raises `ChecksumError` saying what is wrong.
`write_durably` puts a whole file in place so that a crash leaves the old file or the
new one, never a mix (temporary file, fsync, rename, fsync of the directory).

A full disk is an error of its own, `DiskFull`, an OSError whose message names the
place (``disk full at runs/r1/dataset/segments.log``); `disk_full_at(path)` turns
ENOSPC and EDQUOT raised inside it into one. The learner refuses a segment it cannot
store with an error reply that starts with `DISK_FULL_REPLY`, which actors tell from
other refusals and wait out instead of retrying at once::

    with disk_full_at(path):
        write_durably(path, seal(payload))
    payload = unseal(path.read_bytes())          # ChecksumError if it is damaged
"""

from __future__ import annotations

import errno
import os
import struct
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

RECORD_MAGIC = b"LFIS"
"""The magic of a segment record (the data set's log, a spool file)."""
HEADER = struct.Struct("<4sQI")
"""magic, payload length, crc32 of the payload."""
DISK_FULL_REPLY = "disk full: "
"""How the learner's error reply to a segment it could not store for want of space begins."""
_FULL = (errno.ENOSPC, errno.EDQUOT)


class ChecksumError(ValueError):
    """Bytes that should hold a sealed record do not: the message says why."""


class DiskFull(OSError):
    """A write failed because the file system (or a quota) is full; str() names the place."""

    def __init__(self, path: str | os.PathLike, cause: OSError):
        super().__init__(cause.errno, f"disk full at {path} ({os.strerror(cause.errno or errno.ENOSPC)})")
        self.path = Path(path)

    def __str__(self) -> str:
        return str(self.args[1])


def is_disk_full(e: BaseException) -> bool:
    return isinstance(e, OSError) and e.errno in _FULL


@contextmanager
def disk_full_at(path: str | os.PathLike) -> Iterator[None]:
    """Raise ENOSPC or EDQUOT from the block as `DiskFull` naming ``path``; other errors pass unchanged."""
    try:
        yield
    except DiskFull:
        raise
    except OSError as e:
        if e.errno not in _FULL:
            raise
        raise DiskFull(path, e) from e


def seal(payload: bytes, magic: bytes = RECORD_MAGIC) -> bytes:
    return HEADER.pack(magic, len(payload), zlib.crc32(payload)) + payload


def is_sealed(data: bytes, magic: bytes = RECORD_MAGIC) -> bool:
    """Whether ``data`` starts like a sealed record (its magic), damaged or not."""
    return bytes(data[:4]) == magic


def unseal(data: bytes, magic: bytes = RECORD_MAGIC) -> bytes:
    """The payload of the one sealed record ``data`` holds; `ChecksumError` if it is not whole and intact."""
    if len(data) < HEADER.size:
        raise ChecksumError(f"{len(data)} bytes, shorter than a record's {HEADER.size}-byte header")
    found, length, crc = HEADER.unpack_from(data)
    if found != magic:
        raise ChecksumError(f"magic {found!r}, not {magic!r}")
    if HEADER.size + length != len(data):
        raise ChecksumError(f"the header says {length} payload bytes, the file holds {len(data) - HEADER.size}")
    payload = bytes(data[HEADER.size :])
    if zlib.crc32(payload) != crc:
        raise ChecksumError(f"checksum mismatch: crc32 {zlib.crc32(payload):08x}, recorded {crc:08x}")
    return payload


def write_all(fd: int, data: bytes, offset: int | None = None) -> None:
    """Write all of ``data`` to ``fd`` (at ``offset`` with pwrite, else at the file position)."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view) if offset is None else os.pwrite(fd, view, offset)
        view = view[n:]
        if offset is not None:
            offset += n


def write_durably(path: Path, data: bytes, tmp: Path | None = None) -> None:
    """Replace ``path`` by a file holding ``data``, atomically and durably (DiskFull if there is no room).

    ``tmp`` (default ``.<name>.tmp`` beside it) must be on the same file system; it is
    removed if the write fails."""
    tmp = tmp or path.with_name(f".{path.name}.tmp")
    with disk_full_at(path):
        write_synced(tmp, data)
        os.replace(tmp, path)
        fsync_dir(path.parent)


def write_synced(path: Path, data: bytes) -> None:
    """Create (or truncate) ``path`` holding ``data``, flushed to disk; removed again if the write fails."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o644)
    try:
        write_all(fd, data)
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        path.unlink(missing_ok=True)
        raise
    os.close(fd)


def fsync_dir(path: Path) -> None:
    """Flush a directory's entries (a new or renamed file's name) to disk."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
