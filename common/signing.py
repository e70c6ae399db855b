"""Signed weights: the learner signs each weights message with its run's Ed25519 key, and an actor checks the signature before it decodes a byte.

A run's key pair lives in ``<run dir>/signing/`` (a folder only its owner may enter):
``weights.key``, the private key (PKCS#8 PEM, owner-only 0600), and ``weights.pub``,
the public key (PEM), which the launcher hands every actor (``lfi actor
--weights-key``; another host's actors get a copy of the file). `ensure_key_pair`
makes the pair once per run and finds it again after that, so a learner restarted
with ``--resume`` signs with the key its actors already hold. On the wire a signed
message is ``b"LFW2" | signature (64 bytes) | message``, the signature being over
``b"lfi/weights/v2\\0" | run name | b"\\0" | SHA-256(message)``: the message is hashed
once, by hashlib (a weights message is up to 256 MB; SHA-256 runs on the CPU's SHA
instructions, 2-3 times as fast as the SHA-512 the v1 signature was over, which has no such instructions here),
and the run is named, so signed weights of one run are no weights of another even under
the same key. (``LFW1``, signed over SHA-512, is no longer read.) Verification raises
`SignatureError`, a `common.codec.CodecError`, so a receiver refuses a forged, unsigned
or altered message exactly as it refuses a malformed one::

    signer = WeightsSigner.for_run(run_dir, run)                  # the learner
    session.put(keys.learner_weights(run), signer.sign(encode_weights(payload, policy, fp)))

    verifier = WeightsVerifier.from_file(public_key_path(run_dir), run)   # an actor
    msg = decode_weights(verifier.verify(sample.payload.to_bytes()))
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import stat
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from common.codec import MAX_MESSAGE_BYTES, CodecError
from common.durable import fsync_dir

MAGIC = b"LFW2"
SIGNATURE_BYTES = 64
HEADER_BYTES = len(MAGIC) + SIGNATURE_BYTES
MAX_SIGNED_BYTES = HEADER_BYTES + MAX_MESSAGE_BYTES["weights"]
CONTEXT = b"lfi/weights/v2\0"
"""Prefixed to what is signed: a signature made for anything else (another protocol, a later format) never verifies here."""

SIGNING_DIR = "signing"
PRIVATE_KEY_NAME = "weights.key"
PUBLIC_KEY_NAME = "weights.pub"


class SignatureError(CodecError):
    """Weights that are not signed by the run's key, or not exactly as signed."""


class SigningKeyError(RuntimeError):
    """A key file that is missing, unreadable, too open, or not an Ed25519 key; the message names the file."""


def signing_dir(run_dir: str | os.PathLike) -> Path:
    return Path(run_dir) / SIGNING_DIR


def public_key_path(run_dir: str | os.PathLike) -> Path:
    """Where a run's public key lives: what an actor on the learner's host verifies weights with."""
    return signing_dir(run_dir) / PUBLIC_KEY_NAME


def _signed_data(run: str, message) -> bytes:
    return CONTEXT + run.encode("utf-8") + b"\0" + hashlib.sha256(message).digest()


class WeightsSigner:
    """The learner's private key and the run it signs for."""

    def __init__(self, private_key: Ed25519PrivateKey, run: str):
        self._key, self.run = private_key, run

    @classmethod
    def for_run(cls, run_dir: str | os.PathLike, run: str) -> WeightsSigner:
        """The run's key pair, made now if the run has none (`ensure_key_pair`)."""
        private, _ = ensure_key_pair(run_dir)
        return cls(_load_private(private), run)

    def public_key(self) -> Ed25519PublicKey:
        return self._key.public_key()

    def sign(self, message: bytes) -> bytes:
        """``message`` framed with its signature, as it goes on the bus."""
        if len(message) > MAX_MESSAGE_BYTES["weights"]:
            raise CodecError(f"weights: message is {len(message)} bytes, over the {MAX_MESSAGE_BYTES['weights']}-byte cap")
        return MAGIC + self._key.sign(_signed_data(self.run, message)) + message


class WeightsVerifier:
    """An actor's copy of the learner's public key, and the run it expects weights of."""

    def __init__(self, public_key: Ed25519PublicKey, run: str):
        self._key, self.run = public_key, run

    @classmethod
    def from_file(cls, path: str | os.PathLike, run: str) -> WeightsVerifier:
        return cls(load_public_key(path), run)

    def verify(self, data) -> memoryview:
        """The message inside signed ``data`` (a view, no copy); `SignatureError` unless the run's key signed exactly these bytes."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise SignatureError(f"signed weights: expected bytes, got {type(data).__name__}")
        view = memoryview(data).cast("B")
        if view.nbytes > MAX_SIGNED_BYTES:
            raise SignatureError(f"signed weights: {view.nbytes} bytes, over the {MAX_SIGNED_BYTES}-byte cap")
        if view.nbytes <= HEADER_BYTES or view[: len(MAGIC)] != MAGIC:
            raise SignatureError(f"weights are not signed (no {MAGIC.decode()} signature header): refused")
        signature, message = view[len(MAGIC) : HEADER_BYTES], view[HEADER_BYTES:]
        try:
            self._key.verify(bytes(signature), _signed_data(self.run, message))
        except InvalidSignature:
            raise SignatureError(f"weights signature does not verify with the learner's key of run {self.run!r}: forged or altered, refused") from None
        return message


# -- key files --------------------------------------------------------------------------------------


def ensure_key_pair(run_dir: str | os.PathLike) -> tuple[Path, Path]:
    """``(private key path, public key path)`` of the run in ``run_dir``, made now if absent.

    Safe against a second process doing the same at the same time (the launcher and a
    learner): each key file appears whole or not at all, and the first one made wins.
    """
    folder = signing_dir(run_dir)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    private, public = folder / PRIVATE_KEY_NAME, folder / PUBLIC_KEY_NAME
    if not private.exists():
        pem = Ed25519PrivateKey.generate().private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
        _create_once(private, pem, 0o600)
    key = _load_private(private)
    pem = key.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    if not public.exists():
        _create_once(public, pem, 0o644)
    if public.read_bytes() != pem:
        raise SigningKeyError(f"{public} is not the public key of {private}: remove it and it is made again from the private key")
    return private, public


def load_public_key(path: str | os.PathLike) -> Ed25519PublicKey:
    path = Path(path)
    try:
        key = serialization.load_pem_public_key(path.read_bytes())
    except OSError as e:
        raise SigningKeyError(f"cannot read the weights public key {path}: {e.strerror or e}") from e
    except ValueError as e:
        raise SigningKeyError(f"{path} is not a PEM public key: {e}") from e
    if not isinstance(key, Ed25519PublicKey):
        raise SigningKeyError(f"{path} holds a {type(key).__name__}, not an Ed25519 public key")
    return key


def _load_private(path: Path) -> Ed25519PrivateKey:
    try:
        mode = path.stat().st_mode
        if stat.S_IMODE(mode) & 0o077:
            raise SigningKeyError(f"permissions {stat.S_IMODE(mode):04o} on {path} are too open: the private key must be owner-only (chmod 600 {path})")
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except OSError as e:
        raise SigningKeyError(f"cannot read the weights private key {path}: {e.strerror or e}") from e
    except (ValueError, TypeError) as e:
        raise SigningKeyError(f"{path} is not an unencrypted PEM private key: {e}") from e
    if not isinstance(key, Ed25519PrivateKey):
        raise SigningKeyError(f"{path} holds a {type(key).__name__}, not an Ed25519 private key")
    return key


def _create_once(path: Path, data: bytes, mode: int) -> None:
    """Write ``path`` whole, unless it exists already (then another process made it first)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, mode)
    try:
        os.fchmod(fd, mode)  # whatever the umask
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    try:
        os.link(tmp, path)  # fails if it exists: the first one made is the key
    except FileExistsError:
        pass
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    fsync_dir(path.parent)
