"""`lfi fuzz`'s settings, in a module of their own: the command (fuzz_cli.py) and the engine
(fuzz.py) both read them, and neither imports the other's module for them."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from common.settings import flag

ROOT = Path(__file__).resolve().parents[3]
SIGNED = "signed-weights"
"""The target that feeds signed weights to the signature check (common/signing.py) rather than a decoder."""


@dataclass
class FuzzSettings:
    """What `lfi fuzz` feeds, and how much."""

    mutations: int = 100_000
    """Mutated payloads per target (each message kind's decoder, and signed-weights)."""
    targets: list[str] = field(default_factory=list, metadata=flag("target"))
    """Targets to fuzz (repeatable; default all): a message kind of common/codec.py, or signed-weights."""
    seed: int = 0
    """Seed of the mutations."""
    seeds_dir: str = str(ROOT / "tests" / "data" / "codec_payloads")
    """The recorded payloads mutations start from."""
    out: str | None = None
    """Also write the tallies as JSON here."""

    def __post_init__(self):
        if self.mutations < 1:
            raise ValueError(f"mutations must be at least 1, got {self.mutations}")
