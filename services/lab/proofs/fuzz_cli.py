"""`lfi fuzz`'s command; its settings are services/lab/proofs/fuzz_settings.py, the mutations
and the decoders they feed services/lab/proofs/fuzz.py.

Apart so that `lfi --help` stays instant: this module needs neither numpy nor the codec,
and the command imports services/lab/proofs/fuzz.py only when it runs::

    nice lfi fuzz --mutations 100000 --out fuzz.json
    lfi fuzz --target weights --target signed-weights --mutations 2000
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from common.options import settings_command
from services.lab.proofs.fuzz_settings import SIGNED, FuzzSettings

if TYPE_CHECKING:
    from services.lab.proofs.fuzz import Tally


def check_targets(settings: FuzzSettings, _chosen: frozenset[str]) -> None:
    """Refuse a target that is neither a message kind nor signed-weights (the kinds are the codec's: checked when the command runs)."""
    from services.lab.proofs.fuzz import KINDS

    unknown = sorted(set(settings.targets) - {*KINDS, SIGNED})
    if unknown:
        raise ValueError(f"unknown fuzz targets {unknown}; choose from {[*KINDS, SIGNED]}")


@settings_command(FuzzSettings, check=check_targets)
def fuzz_command(settings: FuzzSettings):
    """Feed mutated payloads to every decoder and to the signed-weights check; exit 1 if anything but a designed refusal escapes."""
    from services.lab.proofs.fuzz import run_fuzz

    typer.echo(f"{'target':15} {'mutations':>9} {'refused':>9} {'accepted':>9} {'same':>7} {'catch':>5} {'other':>5} {'reenc':>5} {'cross':>5} {'s':>7}")
    tallies = run_fuzz(settings, report=lambda t: typer.echo(_line(t)))
    total = sum(t.mutations for t in tallies)
    typer.echo(f"{total:,} payloads in {sum(t.seconds for t in tallies):.1f} s; failures: {sum(t.failures for t in tallies)}")
    for t in tallies:
        for example in t.examples:
            typer.echo(f"  {t.target}: {example}")
    if settings.out:
        Path(settings.out).write_text(json.dumps([dataclasses.asdict(t) for t in tallies], indent=1))
    if any(t.failures for t in tallies):
        raise typer.Exit(1)


def _line(t: Tally) -> str:
    """One target's tally as a row of the table `fuzz_command` prints."""
    return (
        f"{t.target:15} {t.mutations:9,} {t.refused:9,} {t.accepted:9,} {t.unchanged:7,} "
        f"{t.catch_all:5} {t.unexpected:5} {t.reencode_failures:5} {t.cross_accepted + t.forged:5} {t.seconds:7.1f}"
    )
