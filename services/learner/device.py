"""Where the learner trains and in which precision: the `--device` and `--precision` choices.

`resolve_device` turns ``auto|cpu|cuda`` into a `torch.device` (``auto`` takes a GPU
when torch sees one; ``cuda`` without one is an error, not a silent fallback), and
`resolve_precision` turns ``auto|fp32|bf16`` into the dtype the forward pass computes
in under autocast. ``auto`` picks bfloat16 where the hardware has it: a CUDA device
that supports it, or a CPU with AVX-512 BF16 or AMX (``avx512_bf16``/``amx_bf16`` in
/proc/cpuinfo), where oneDNN runs the convolutions on bfloat16 units. Parameters, their
gradients and Adam's moments stay float32 in every mode, so the weights published to
actors are the same kind of tensors whatever the choice. The learner uses it as::

    device = resolve_device(settings.device)
    dtype = resolve_precision(settings.precision, device)
    with autocast(device, dtype):
        total, terms = loss(model, batch)
"""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

import torch

from services.learner.device_choices import Device, Precision

log = logging.getLogger(__name__)

DEVICES = tuple(d.value for d in Device)
PRECISIONS = tuple(p.value for p in Precision)
CPU_BF16_FLAGS = ("avx512_bf16", "amx_bf16")
"""/proc/cpuinfo flags of the instructions that make bfloat16 faster than float32 on a CPU."""


class DeviceError(RuntimeError):
    """The device or precision asked for is not available here."""


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> set[str]:
    """The CPU's feature flags as the kernel reports them (empty where there is no /proc/cpuinfo)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def cpu_supports_bf16(flags: set[str] | None = None) -> bool:
    """Whether this CPU computes bfloat16 natively (and oneDNN, which runs the convolutions, is there)."""
    flags = cpu_flags() if flags is None else flags
    return torch.backends.mkldnn.is_available() and any(f in flags for f in CPU_BF16_FLAGS)


def resolve_device(name: str) -> torch.device:
    """``auto`` → cuda if torch sees a GPU, else cpu; ``cuda`` without one raises `DeviceError`."""
    if name not in DEVICES:
        raise ValueError(f"device must be one of {DEVICES}, got {name!r}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise DeviceError(
            f"--device cuda, but torch {torch.__version__} sees no CUDA device (built with CUDA {torch.version.cuda or 'none'}); use --device cpu or auto"
        )
    return torch.device(name)


def resolve_precision(name: str, device: torch.device, flags: set[str] | None = None) -> torch.dtype:
    """The autocast dtype for ``name`` on ``device``: torch.float32 (no autocast) or torch.bfloat16."""
    if name not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {name!r}")
    if name == "fp32":
        return torch.float32
    native = torch.cuda.is_bf16_supported() if device.type == "cuda" else cpu_supports_bf16(flags)
    if name == "auto":
        return torch.bfloat16 if native else torch.float32
    if not native:
        if device.type == "cuda":
            raise DeviceError(f"--precision bf16, but CUDA device {torch.cuda.get_device_name(device)} has no bfloat16; use fp32 or auto")
        log.warning("--precision bf16 on a CPU without %s: correct, but emulated and slower than fp32", "/".join(CPU_BF16_FLAGS))
    return torch.bfloat16


def check_available(device: str, precision: str) -> None:
    """ValueError (a command line's exit 2, before anything starts) if `device` or `precision` is not to be had here."""
    try:
        resolve_precision(precision, resolve_device(device))
    except DeviceError as e:
        raise ValueError(str(e)) from None


def precision_name(dtype: torch.dtype) -> str:
    return {torch.float32: "fp32", torch.bfloat16: "bf16"}[dtype]


def autocast(device: torch.device, dtype: torch.dtype):
    """Mixed precision for the forward pass and the loss; nothing at all in fp32."""
    if dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


def configure_determinism(device: torch.device) -> None:
    """Deterministic algorithms, as bit-reproducible as the device allows.

    On the CPU every op the learner uses has a deterministic kernel. On CUDA some have
    none (adaptive average pooling's backward, in the resnet trunk): there it warns
    instead of failing, and runs are reproducible only up to those ops. Filling fresh
    tensors with NaN, which deterministic mode does to expose reads of uninitialised
    memory, is switched off: no kernel here reads memory it has not written, and the
    fill cost ~10% of a training step on the CPU.
    """
    if device.type == "cuda":
        # cuBLAS is deterministic only with a fixed workspace; read when its handle is made.
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=device.type == "cuda")
    # A property on the module's class (torch's own trick), which type checkers do not see.
    torch.utils.deterministic.fill_uninitialized_memory = False  # type: ignore[attr-defined]
