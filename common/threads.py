"""How torch's CPU threads wait for each other: passively, unless the user said otherwise.

torch's CPU build runs its intra-op threads on GNU OpenMP (libgomp), whose threads
spin at every barrier before they sleep (`OMP_WAIT_POLICY` unset: spin ~300,000 times).
A training step at batch 64 is many small ops, so many barriers; with as many threads
as cores and any other busy process on the machine, one thread is descheduled and the
other spins away its time slice waiting for it. Measured on this project's 2-core CPU
(no AMX / AVX-512 BF16, fp32) beside other CPU-bound work: the branched policy trained
at 470 samples/s with 2 spinning threads, 860 with passive ones, 917 with one thread;
the sub-goal policy 70 / 178 / 142 (`docs/benchmarks.md`).

libgomp reads the variable once, when torch loads it, so it must be in the
environment before the first ``import torch`` of the process: ``common/__init__.py``
calls `prefer_passive_waiting` (every entry point imports `common` before torch), and
child processes inherit it. A value the user set (``OMP_WAIT_POLICY=ACTIVE``) is kept.
"""

from __future__ import annotations

import os

WAIT_POLICY = "OMP_WAIT_POLICY"


def prefer_passive_waiting(environ: dict[str, str] | os._Environ = os.environ) -> str:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` unless it is set already; returns the policy in effect."""
    return environ.setdefault(WAIT_POLICY, "PASSIVE")
