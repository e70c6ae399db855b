"""`lfi fuzz`: mutated payloads fed to every decoder of common/codec.py and to the signed-weights check, counting what escapes.

The seeds are recorded payloads of every message kind (``tests/data/codec_payloads``).
Each mutation is at the byte level (bit flips, overwrites biased to msgpack's type
markers, truncation, insertion, a length prefix far past the end, garbage) or, one in
three, at the structure level (a value anywhere in the message's tree replaced by an
ill-typed one, a key dropped or added); it goes to its own kind's decoder and to the
next kind's. A decoder may accept a mutation (a flipped bit inside a frame is still a
frame) and must then re-encode what it returned; it may refuse it with `CodecError`,
and only by a check made on purpose, never by the catch-all that turns an unforeseen
failure into a refusal ("malformed message"). Anything else is a bug, counted under
``unexpected``. For ``signed-weights``, the seeds are the weights payloads signed with a
key made for the run; every mutation that changes a byte must be refused by the
signature, before anything is decoded. The suite runs a few thousand mutations per kind
(tests/common/test_codec_fuzz.py); the command is services/lab/proofs/fuzz_cli.py, which
imports this module only when it runs, and its settings services/lab/proofs/fuzz_settings.py. The full run::

    nice lfi fuzz --mutations 100000 --out fuzz.json
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from common import codec
from common.codec import CodecError
from services.lab.proofs.fuzz_settings import SIGNED, FuzzSettings

KINDS = sorted(codec.MAX_MESSAGE_BYTES)
CATCH_ALL = "malformed message"
"""What `common.codec` says when a check it did not make on purpose failed."""
MARKERS = [0x00, 0x7F, 0x80, 0x90, 0xA0, 0xC0, 0xC1, 0xC2, 0xC3, 0xC4, 0xC7, 0xCA, 0xCB, 0xCF, 0xD3, 0xD4, 0xD9, 0xDC, 0xDD, 0xDE, 0xDF, 0xFF]
VALUES: tuple[object, ...] = (
    None,
    True,
    False,
    0,
    -1,
    2,
    2**31,
    2**63,
    2**64 - 1,
    -(2**63),
    1.5,
    -0.0,
    math.nan,
    math.inf,
    -math.inf,
    1e308,
    "",
    "x" * 300,
    "a/b",
    "tab\there",
    "é",
    b"",
    b"\x00\x01",
    [],
    [1, 2],
    [[[]]],
    {},
    {"a": 1},
    {1: 2},
    {"dtype": "uint8", "shape": [3], "data": b"\x01"},
    {"dtype": "bool", "shape": [2], "data": b"\x01\x07"},
    {"dtype": "float32", "shape": [2**40], "data": b""},
    msgpack.ExtType(1, b"x"),
    msgpack.Timestamp(0, 1),
)
"""Ill-typed values a structure mutation puts anywhere in a message."""


def bytes_mutation(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    how = rng.integers(6)
    if how == 0:
        for _ in range(rng.integers(1, 9)):
            b[rng.integers(len(b))] ^= 1 << int(rng.integers(8))
    elif how == 1:
        for _ in range(rng.integers(1, 5)):
            b[rng.integers(len(b))] = MARKERS[rng.integers(len(MARKERS))] if rng.random() < 0.8 else int(rng.integers(256))
    elif how == 2:
        b = b[: rng.integers(len(b))]
    elif how == 3:
        at = rng.integers(len(b) + 1)
        b[at:at] = rng.integers(0, 256, rng.integers(1, 16), dtype=np.uint8).tobytes()
    elif how == 4:  # a length prefix far past the end
        at = rng.integers(len(b))
        b[at : at + 5] = bytes([0xDD if rng.random() < 0.5 else 0xDF, 0x7F, 0xFF, 0xFF, 0xFF])
    else:
        b = bytearray(rng.integers(0, 256, rng.integers(0, 64), dtype=np.uint8).tobytes())
    return bytes(b)


def structure_mutation(data: bytes, rng: np.random.Generator) -> bytes:
    """One value somewhere in the message's tree replaced by an ill-typed one (or a key dropped or added)."""
    obj = msgpack.unpackb(data, raw=False)
    node = obj
    while True:
        keys = list(range(len(node))) if isinstance(node, list) else list(node)
        if not keys:
            break
        key = keys[rng.integers(len(keys))]
        child = node[key]
        if isinstance(child, (dict, list)) and child and rng.random() < 0.6:
            node = child
            continue
        how = rng.random()
        if isinstance(node, dict) and how < 0.1:
            del node[key]
        elif isinstance(node, dict) and how < 0.2:
            node["extra_field"] = VALUES[rng.integers(len(VALUES))]
        else:
            node[key] = VALUES[rng.integers(len(VALUES))]
        break
    return msgpack.packb(obj, use_bin_type=True)


def reencode(kind: str, obj) -> bytes:
    """Encode a decoded message of `kind` again, through the codec's encoder for that kind."""
    if kind == "state":
        return codec.encode_state(obj.actor_id, obj.episode, obj.features, obj.extra, policy_version=obj.policy_version, driver=obj.driver)
    if kind == "verdict":
        return codec.encode_verdict(*obj)
    if kind == "ack":
        return codec.encode_ack(obj.segment_id, obj.stored, obj.duplicate, obj.reason)
    if kind == "metrics":
        return codec.encode_metrics(obj.role, obj.id, obj.values)
    if kind == "weights":
        return codec.encode_weights(obj.payload, obj.policy, obj.fingerprint)
    return getattr(codec, f"encode_{kind}")(obj)


def load_seeds(directory: Path) -> dict[str, list[bytes]]:
    """The recorded payloads of each kind in ``directory`` (not the ``.expect`` descriptions)."""
    seeds = {kind: [p.read_bytes() for p in sorted(directory.glob(f"{kind}_*.msgpack")) if not p.name.endswith(".expect.msgpack")] for kind in KINDS}
    missing = [kind for kind, found in seeds.items() if not found]
    if missing:
        raise FileNotFoundError(f"no seed payloads of {', '.join(missing)} in {directory}")
    return seeds


@dataclass
class Tally:
    """What the mutations of one target did."""

    target: str
    mutations: int = 0
    refused: int = 0
    """Refused with a `CodecError` made on purpose."""
    accepted: int = 0
    unchanged: int = 0
    """Mutations that left the seed's bytes as they were (signed-weights: must verify)."""
    catch_all: int = 0
    """Refusals by the codec's catch-all: a check it did not make on purpose (must be 0)."""
    unexpected: int = 0
    """Exceptions other than `CodecError` (must be 0)."""
    reencode_failures: int = 0
    """Accepted messages that did not re-encode and decode again (must be 0)."""
    cross_accepted: int = 0
    """Mutations another kind's decoder accepted (must be 0)."""
    forged: int = 0
    """signed-weights: payloads with a byte changed that verified all the same (must be 0)."""
    seconds: float = 0.0
    examples: list[str] = field(default_factory=list)
    """The first few failures, for the report."""

    @property
    def failures(self) -> int:
        return self.catch_all + self.unexpected + self.reencode_failures + self.cross_accepted + self.forged

    def fail(self, what: str, how: str) -> None:
        setattr(self, what, getattr(self, what) + 1)
        if len(self.examples) < 5:
            self.examples.append(f"{what}: {how}"[:300])


def _mutate(base: bytes, i: int, rng: np.random.Generator, structured: bool) -> bytes:
    return structure_mutation(base, rng) if structured and i % 3 == 0 else bytes_mutation(base, rng)


def _try(tally: Tally, decode: Callable[[bytes], object], data: bytes) -> tuple[bool, object]:
    """(accepted, object) of one decode, every outcome but acceptance counted in ``tally``."""
    try:
        return True, decode(data)
    except CodecError as e:
        if CATCH_ALL in str(e):
            tally.fail("catch_all", str(e))
        else:
            tally.refused += 1
    except Exception as e:  # what the fuzzing is for: nothing but CodecError may escape
        tally.fail("unexpected", f"{type(e).__name__}: {e}")
    return False, None


def fuzz_kind(kind: str, seeds: dict[str, list[bytes]], mutations: int, seed: int = 0) -> Tally:
    """``mutations`` mutated payloads of ``kind`` to its decoder and the next kind's."""
    rng = np.random.default_rng([seed, sum(map(ord, kind))])
    decode = getattr(codec, f"decode_{kind}")
    other = getattr(codec, f"decode_{KINDS[(KINDS.index(kind) + 1) % len(KINDS)]}")
    tally, start = Tally(kind), time.perf_counter()
    for i in range(mutations):
        base = seeds[kind][rng.integers(len(seeds[kind]))]
        data = _mutate(base, i, rng, structured=True)
        tally.mutations += 1
        tally.unchanged += data == base
        accepted, obj = _try(tally, decode, data)
        if accepted:
            tally.accepted += 1
            empty_road = kind == "road" and all(len(line) == 0 for line in obj.lines)  # type: ignore[attr-defined]
            if not empty_road:  # an empty road decodes as one empty line, which does not encode
                try:
                    decode(reencode(kind, obj))
                except Exception as e:
                    tally.fail("reencode_failures", f"{type(e).__name__}: {e}")
        cross = Tally(kind)
        if _try(cross, other, data)[0]:
            tally.fail("cross_accepted", f"{len(data)} bytes")
        tally.catch_all += cross.catch_all
        tally.unexpected += cross.unexpected
    tally.seconds = time.perf_counter() - start
    return tally


def fuzz_signed_weights(seeds: dict[str, list[bytes]], mutations: int, seed: int = 0) -> Tally:
    """Signed weights, mutated: every changed payload must be refused by `WeightsVerifier` before it is decoded."""
    from common.signing import WeightsSigner, WeightsVerifier

    with tempfile.TemporaryDirectory() as d:
        signer = WeightsSigner.for_run(d, "fuzz")
    verifier = WeightsVerifier(signer.public_key(), "fuzz")
    signed = [signer.sign(payload) for payload in seeds["weights"]]

    def open_weights(data: bytes):
        return codec.decode_weights(bytes(verifier.verify(data)))

    rng = np.random.default_rng([seed, sum(map(ord, SIGNED))])
    tally, start = Tally(SIGNED), time.perf_counter()
    for _ in range(mutations):
        base = signed[rng.integers(len(signed))]
        data = bytes_mutation(base, rng)
        tally.mutations += 1
        changed = data != base
        tally.unchanged += not changed
        accepted, _ = _try(tally, open_weights, data)
        if accepted:
            tally.accepted += 1
            if changed:
                tally.fail("forged", f"a changed payload of {len(data)} bytes verified")
        elif not changed:
            tally.fail("unexpected", "the seed itself was refused")
    tally.seconds = time.perf_counter() - start
    return tally


def run_fuzz(settings: FuzzSettings, report: Callable[[Tally], None] | None = None) -> list[Tally]:
    """Every target of ``settings`` (all of them if it names none), each tally handed to ``report`` as it is done."""
    seeds = load_seeds(Path(settings.seeds_dir))
    tallies = []
    for target in settings.targets or [*KINDS, SIGNED]:
        if target == SIGNED:
            tally = fuzz_signed_weights(seeds, settings.mutations, settings.seed)
        else:
            tally = fuzz_kind(target, seeds, settings.mutations, settings.seed)
        tallies.append(tally)
        if report is not None:
            report(tally)
    return tallies
