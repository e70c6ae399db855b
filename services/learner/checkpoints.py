"""The learner's checkpoints on disk: written durably with a digest, the newest few kept, the latest found or a clear error.

A checkpoint folder (``runs/<run>/checkpoints/``) holds ``learner-v<N>.pt`` (what
`services.learner.learner.Learner.save` hands over, written by ``torch.save``), beside
each its digest ``learner-v<N>.pt.sha256`` in sha256sum's format (``sha256sum -c``
checks it by hand), and ``latest.pt``, a symlink to the newest. `save_checkpoint`
writes the digest, then the checkpoint (each a temporary file, fsync, rename, fsync of
the folder), then switches ``latest.pt`` (a new symlink renamed over it, the folder
fsynced again), then deletes all but the newest ``keep``: a crash at any point leaves
``latest.pt`` on a whole, verified checkpoint. `load_latest` follows ``latest.pt``,
checks the digest and loads with ``torch.load(weights_only=True)`` (tensors, numbers,
strings: never code). A dangling ``latest.pt``, a damaged checkpoint, or checkpoints
without ``latest.pt`` is a `CheckpointError` that says what is wrong and which older
checkpoint is there to go back to; resuming never quietly starts training again.
`verify_checkpoints` checks a whole folder for `lfi dataset check`::

    save_checkpoint(run_dir / "checkpoints", version, state, keep=3)
    state = load_latest(run_dir / "checkpoints")        # None: no checkpoint yet
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import re
from pathlib import Path

from common.durable import disk_full_at, fsync_dir, write_durably

log = logging.getLogger(__name__)

LATEST = "latest.pt"
DIGEST_SUFFIX = ".sha256"
_NAME = re.compile(r"learner-v(-?\d+)\.pt")


class CheckpointError(RuntimeError):
    """A checkpoint folder that cannot be resumed from as it is; the message says why and what to do."""


def checkpoint_name(version: int) -> str:
    return f"learner-v{version}.pt"


def checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """(version, path) of every checkpoint in ``directory``, oldest first."""
    found = []
    for path in directory.glob("learner-v*.pt"):
        m = _NAME.fullmatch(path.name)
        if m is not None:
            found.append((int(m.group(1)), path))
    return sorted(found)


def save_checkpoint(directory: str | os.PathLike, version: int, state: dict, keep: int) -> Path:
    """Write ``state`` as version ``version``'s checkpoint, point latest.pt at it, keep the newest ``keep``; returns its path.

    Raises `common.durable.DiskFull` if there is no room (latest.pt still names the previous one)."""
    import torch

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(state, buf)
    data = buf.getvalue()
    path = directory / checkpoint_name(version)
    write_durably(path.with_name(path.name + DIGEST_SUFFIX), f"{hashlib.sha256(data).hexdigest()}  {path.name}\n".encode())
    write_durably(path, data)
    with disk_full_at(directory):
        tmp = directory / f".{LATEST}.tmp"
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(path.name)
        os.replace(tmp, directory / LATEST)
        fsync_dir(directory)  # the switch itself must survive a crash
    prune(directory, keep)
    return path


def prune(directory: Path, keep: int) -> list[Path]:
    """Delete all checkpoints but the newest ``keep`` and latest.pt's, with their digests; returns what went."""
    if keep < 1:
        raise ValueError(f"keep at least one checkpoint, not {keep}")
    latest = _target(directory)
    kept = {p for _, p in checkpoints(directory)[-keep:]} | ({latest} if latest is not None else set())
    gone = [p for _, p in checkpoints(directory) if p not in kept]
    gone += [d for d in directory.glob(f"learner-v*.pt{DIGEST_SUFFIX}") if Path(str(d).removesuffix(DIGEST_SUFFIX)) not in kept]
    for path in gone:
        path.unlink(missing_ok=True)
    if gone:
        fsync_dir(directory)
        log.debug("pruned %d files from %s", len(gone), directory)
    return gone


def load_latest(directory: str | os.PathLike) -> dict | None:
    """The state latest.pt points to, verified; None if the folder holds no checkpoint at all."""
    directory = Path(directory)
    latest = directory / LATEST
    if not latest.is_symlink() and not latest.exists():
        found = checkpoints(directory) if directory.is_dir() else []
        if not found:
            return None
        raise CheckpointError(f"{latest} is missing, yet {directory} holds {len(found)} checkpoints; {_way_back(directory, None)}")
    path = _target(directory)
    if path is None or not path.is_file():
        # Not "no checkpoint": resuming must not quietly start training again from version -1.
        raise CheckpointError(f"{latest} points to {os.readlink(latest)}, which does not exist; {_way_back(directory, path)}")
    problem = verify_checkpoint(path)
    if problem is not None:
        raise CheckpointError(f"{path}: {problem}; {_way_back(directory, path)}")
    return _load(path)


def load_checkpoint(path: Path) -> dict:
    """One checkpoint file (``learner-v<N>.pt`` or latest.pt), verified like `load_latest`'s; `CheckpointError` if it is not whole."""
    problem = verify_checkpoint(path)
    if problem is not None:
        raise CheckpointError(f"{path}: {problem}")
    return _load(path)


def verify_checkpoint(path: Path) -> str | None:
    """What is wrong with one checkpoint file (None: its digest matches, or it has none and loads)."""
    digest_path = path.with_name(path.name + DIGEST_SUFFIX)
    try:
        data = path.read_bytes()
    except OSError as e:
        return f"cannot be read ({e})"
    if digest_path.is_file():
        recorded = digest_path.read_text().split()[:1]
        actual = hashlib.sha256(data).hexdigest()
        return None if recorded == [actual] else f"damaged: sha256 {actual[:16]}..., recorded {(recorded or ['nothing'])[0][:16]}..."
    # Written before checkpoints had digests: that it loads is all there is to check.
    try:
        _load(path)
    except CheckpointError as e:
        return str(e).removeprefix(f"{path}: ")
    log.warning("%s has no digest (written by an older version): loaded unverified", path)
    return None


def verify_checkpoints(directory: Path) -> tuple[list[str], list[str]]:
    """(damage, notes) of a checkpoint folder: each damaged checkpoint or broken latest.pt, and what is merely worth saying."""
    damage, notes = [], []
    found = checkpoints(directory)
    for _, path in found:
        problem = verify_checkpoint(path)
        if problem is not None:
            damage.append(f"{path}: {problem}")
    latest = directory / LATEST
    if latest.is_symlink() or latest.exists():
        target = _target(directory)
        if target is None or not target.is_file():
            damage.append(f"{latest} points to {os.readlink(latest)}, which does not exist")
    elif found:
        damage.append(f"{latest} is missing, yet {len(found)} checkpoints are there")
    notes.append(f"{directory}: {len(found)} checkpoints" + (f", the newest version {found[-1][0]}" if found else ""))
    return damage, notes


def _load(path: Path) -> dict:
    import torch

    try:
        # weights_only: a checkpoint is data (tensors, numbers, strings), never code.
        # map_location: a checkpoint written on a GPU opens on a machine without one.
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # torch raises RuntimeError, UnpicklingError, EOFError, ... for a file it cannot read
        raise CheckpointError(f"{path}: cannot be loaded ({type(e).__name__}: {str(e)[:200]})") from e


def _target(directory: Path) -> Path | None:
    """The file latest.pt names (latest.pt itself if it is a plain file; None if there is neither)."""
    latest = directory / LATEST
    if not latest.is_symlink():
        return latest if latest.is_file() else None
    return directory / os.readlink(latest)


def _way_back(directory: Path, broken: Path | None) -> str:
    """What a person can do: point latest.pt at the newest checkpoint that verifies, if there is one."""
    for version, path in reversed(checkpoints(directory)):
        if path != broken and verify_checkpoint(path) is None:
            return f"the newest whole checkpoint is version {version}: `ln -sfn {path.name} {directory / LATEST}` resumes from it"
    return "no whole checkpoint is there to go back to: start the run again under a new name, or restore the folder"
