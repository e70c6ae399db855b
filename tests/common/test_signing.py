"""The run's signing key and the signed weights frame: owner-only key files kept across restarts, and a
signature that fails on any change to the bytes (of a small message, and of the sub-goal model's 6.5 MB),
another key, another run, the old SHA-512 frame, or none at all."""

import hashlib
import os
import stat

import numpy as np
import pytest

from common.codec import CodecError, encode_weights
from common.models import ModelSettings, build_model
from common.signing import (
    HEADER_BYTES,
    MAGIC,
    MAX_SIGNED_BYTES,
    SignatureError,
    SigningKeyError,
    WeightsSigner,
    WeightsVerifier,
    ensure_key_pair,
    public_key_path,
)
from common.weights import fingerprint, to_named_tensors

MESSAGE = bytes(np.random.default_rng(0).integers(0, 256, 256, dtype=np.uint8))


def test_the_key_pair_is_owner_only_and_a_restarted_learner_keeps_it(tmp_path):
    private, public = ensure_key_pair(tmp_path)
    assert stat.S_IMODE(private.stat().st_mode) == 0o600 and stat.S_IMODE(private.parent.stat().st_mode) == 0o700
    assert public == public_key_path(tmp_path) and public.read_bytes().startswith(b"-----BEGIN PUBLIC KEY-----")
    first = WeightsSigner.for_run(tmp_path, "r1").sign(MESSAGE)
    again = WeightsSigner.for_run(tmp_path, "r1")  # --resume: the same run folder, the same key
    assert ensure_key_pair(tmp_path) == (private, public) and again.sign(MESSAGE) == first  # Ed25519 is deterministic
    WeightsVerifier.from_file(public, "r1").verify(first)


def test_key_files_that_cannot_be_trusted_are_refused(tmp_path):
    private, public = ensure_key_pair(tmp_path)
    os.chmod(private, 0o644)
    with pytest.raises(SigningKeyError, match="permissions 0644 .* are too open"):
        WeightsSigner.for_run(tmp_path, "r1")
    os.chmod(private, 0o600)
    public.write_bytes(ensure_key_pair(tmp_path / "other")[1].read_bytes())
    with pytest.raises(SigningKeyError, match="is not the public key of"):
        ensure_key_pair(tmp_path)
    with pytest.raises(SigningKeyError, match="cannot read the weights public key"):
        WeightsVerifier.from_file(tmp_path / "missing.pub", "r1")
    (tmp_path / "junk.pub").write_bytes(b"not a key")
    with pytest.raises(SigningKeyError, match="not a PEM public key"):
        WeightsVerifier.from_file(tmp_path / "junk.pub", "r1")


def test_every_single_bit_flip_is_refused(tmp_path):
    signed = WeightsSigner.for_run(tmp_path, "r1").sign(MESSAGE)
    verifier = WeightsVerifier.from_file(public_key_path(tmp_path), "r1")
    assert bytes(verifier.verify(signed)) == MESSAGE
    refused = 0
    for bit in range(len(signed) * 8):  # 2,592 bits: header, signature and message
        flipped = bytearray(signed)
        flipped[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(SignatureError):
            verifier.verify(bytes(flipped))
        refused += 1
    assert refused == (HEADER_BYTES + len(MESSAGE)) * 8


def test_a_byte_changed_anywhere_in_the_real_models_weights_is_refused(tmp_path):
    model = build_model(ModelSettings(policy="subgoal"))
    signed = WeightsSigner.for_run(tmp_path, "r1").sign(encode_weights(to_named_tensors(model, 3), "subgoal", fingerprint(model)))
    verifier = WeightsVerifier.from_file(public_key_path(tmp_path), "r1")
    assert len(signed) > 6_000_000 and verifier.verify(signed).nbytes == len(signed) - HEADER_BYTES
    rng = np.random.default_rng(1)
    # The header, the signature, the message's start (version, fingerprint), its last byte, and 20 bytes anywhere.
    positions = [0, len(MAGIC), HEADER_BYTES, HEADER_BYTES + 40, len(signed) - 1, *rng.integers(0, len(signed), 20)]
    for at in positions:
        forged = bytearray(signed)
        forged[at] ^= int(rng.integers(1, 256))
        with pytest.raises(SignatureError):
            verifier.verify(bytes(forged))
    assert len(positions) == 25


def test_the_old_frame_signed_over_sha512_is_refused(tmp_path):
    """``LFW1``: the signature over the SHA-512 of the message under another context; it verifies no more."""
    signer = WeightsSigner.for_run(tmp_path, "r1")
    old = b"LFW1" + signer._key.sign(b"lfi/weights/v1\0r1\0" + hashlib.sha512(MESSAGE).digest()) + MESSAGE
    verifier = WeightsVerifier.from_file(public_key_path(tmp_path), "r1")
    with pytest.raises(SignatureError, match="no LFW2 signature header"):
        verifier.verify(old)
    with pytest.raises(SignatureError, match="does not verify"):
        verifier.verify(MAGIC + old[len(MAGIC) :])  # the old signature in the new frame


def test_unsigned_truncated_foreign_and_other_run_weights_are_refused(tmp_path):
    signer = WeightsSigner.for_run(tmp_path / "run", "r1")
    verifier = WeightsVerifier.from_file(public_key_path(tmp_path / "run"), "r1")
    signed = signer.sign(MESSAGE)
    cases = {
        "unsigned": MESSAGE,
        "header only": signed[:HEADER_BYTES],
        "truncated": signed[:-1],
        "extended": signed + b"\x00",
        "another key": WeightsSigner.for_run(tmp_path / "stranger", "r1").sign(MESSAGE),
        "another run": WeightsSigner.for_run(tmp_path / "run", "r2").sign(MESSAGE),
        "empty": b"",
    }
    for what, data in cases.items():
        with pytest.raises(SignatureError):
            verifier.verify(data)
        assert what
    with pytest.raises(SignatureError, match="over the"):
        verifier.verify(bytes(MAX_SIGNED_BYTES + 1))
    with pytest.raises(SignatureError, match="expected bytes"):
        verifier.verify("text")
    assert issubclass(SignatureError, CodecError)  # receivers refuse it as they refuse a malformed message
