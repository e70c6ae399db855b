"""Fuzzing every decoder: whatever bytes arrive, only `CodecError` escapes, and what is accepted re-encodes.

A short run of `lfi fuzz` (services/lab/proofs/fuzz.py, which holds the mutations): the seeds
are the recorded payloads of every kind (tests/data/codec_payloads); each is mutated a
few thousand times at the byte level (flips, overwrites biased to msgpack type
markers, truncation, insertion, garbage) and at the structure level (a value anywhere
in the tree replaced by an ill-typed one), then fed to its own decoder and to
another kind's. Signed weights, mutated, never verify.
"""

from pathlib import Path

import pytest

from services.lab.proofs.fuzz import KINDS, fuzz_kind, fuzz_signed_weights, load_seeds

SEEDS = load_seeds(Path(__file__).resolve().parents[1] / "data" / "codec_payloads")
MUTATIONS_PER_KIND = 2500


@pytest.mark.parametrize("kind", KINDS)
def test_mutated_payloads_raise_only_codec_error(kind):
    tally = fuzz_kind(kind, SEEDS, MUTATIONS_PER_KIND)
    # Nothing but designed refusals: no catch-all, no other exception, every accepted message re-encodes,
    # and no other kind's decoder takes it.
    assert tally.failures == 0, tally.examples
    # Most mutations are caught; some (a flipped bit in a frame or a float) are legal messages.
    assert tally.refused > MUTATIONS_PER_KIND // 3 and tally.accepted > 0, tally


def test_mutated_signed_weights_never_verify():
    tally = fuzz_signed_weights(SEEDS, 1000)
    assert tally.failures == 0, tally.examples
    assert (tally.mutations, tally.refused + tally.unchanged, tally.accepted) == (1000, 1000, tally.unchanged)


def test_an_escaping_exception_is_counted_not_missed(monkeypatch):
    from common import codec

    real = codec.decode_ack

    def leaky(data):
        if len(data) % 2:
            raise KeyError("a check nobody wrote")
        return real(data)

    monkeypatch.setattr(codec, "decode_ack", leaky)
    tally = fuzz_kind("ack", SEEDS, 200)
    assert tally.unexpected > 50 and tally.failures == tally.unexpected and "KeyError" in tally.examples[0]
