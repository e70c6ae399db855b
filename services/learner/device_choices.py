"""The learner's `--device` and `--precision` choices, without torch: the settings
(settings.py) offer them and services/learner/device.py resolves them, so neither of
those two modules needs the other for them."""

from __future__ import annotations

import enum


class Device(enum.StrEnum):
    """Where the learner trains (services/learner/device.py)."""

    auto = "auto"
    """A GPU if torch sees one, else the CPU."""
    cpu = "cpu"
    cuda = "cuda"
    """A GPU; an error without one."""


class Precision(enum.StrEnum):
    """What the forward pass computes in (services/learner/device.py); weights stay float32."""

    auto = "auto"
    """bf16 where the device computes it natively (AMX/AVX-512 BF16 CPUs, recent GPUs), else fp32."""
    fp32 = "fp32"
    bf16 = "bf16"
    """bfloat16 autocast."""
