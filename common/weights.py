"""Model weights as named tensors, the only form in which weights cross the wire.

The learner turns its model into a plain payload with ``to_named_tensors(model,
version)`` — ``{"version": int, "tensors": [{"name", "dtype", "shape", "data"}]}``,
data being the tensor's little-endian raw bytes — which any codec (msgpack) can
carry without pickle. An actor calls ``load_named_tensors(model, payload)``: it
checks every field of every tensor against the actor's own model first and raises
`WeightsError` naming the offending tensor, so a bad or mismatched payload leaves
the model that is driving untouched. A floating-point value is out of range when it
is not finite or its magnitude passes `MAX_ABS_WEIGHT`. `fingerprint` summarises an architecture
(names, dtypes, shapes) so two processes can tell cheaply whether they agree.
"""

from __future__ import annotations

import hashlib
import math
from typing import Any

import numpy as np
import torch
from torch import nn

_DTYPE_NAMES: dict[torch.dtype, str] = {
    torch.float16: "float16",
    torch.float32: "float32",
    torch.float64: "float64",
    torch.int8: "int8",
    torch.int16: "int16",
    torch.int32: "int32",
    torch.int64: "int64",
    torch.uint8: "uint8",
    torch.bool: "bool",
}
_PAYLOAD_KEYS = {"version", "tensors"}
MAX_ABS_WEIGHT = 1e3
"""The largest magnitude a weight may have. PyTorch's initial weights are at most 1 in
magnitude (uniform within ±1/sqrt(fan-in), GroupNorm's scale 1) and trained ones here stay
near 0.1; Adam moves a weight by about lr per step, so at the default lr (3e-4) drifting
to 1e3 would take millions of gradient steps. A value past it is a corrupted or forged
tensor, and multiplied through eight layers it overflows float32 into inf and NaN."""
_TENSOR_KEYS = {"name", "dtype", "shape", "data"}


class WeightsError(ValueError):
    """A weights payload that does not fit the model it was meant for."""


def _dtype_name(name: str, tensor: torch.Tensor) -> str:
    try:
        return _DTYPE_NAMES[tensor.dtype]
    except KeyError:
        raise WeightsError(f"tensor {name!r}: dtype {tensor.dtype} has no wire form") from None


def _wire_dtype(dtype_name: str) -> np.dtype:
    return np.dtype(dtype_name).newbyteorder("<")


def _check_version(version: Any) -> int:
    # bool is an int subclass; True is not a version.
    if not isinstance(version, int) or isinstance(version, bool) or version < 0:
        raise WeightsError(f"version must be a non-negative int, got {version!r}")
    return version


def fingerprint(model: nn.Module) -> str:
    """sha256 (hex) of the state dict's names, dtypes and shapes, in order; values do not count."""
    h = hashlib.sha256()
    for name, tensor in model.state_dict().items():
        h.update(f"{name}|{_dtype_name(name, tensor)}|{list(tensor.shape)}\n".encode())
    return h.hexdigest()


def to_named_tensors(model: nn.Module, version: int) -> dict[str, Any]:
    """Every state-dict entry of ``model`` as (name, dtype, shape, little-endian bytes)."""
    tensors = []
    for name, tensor in model.state_dict().items():
        dtype_name = _dtype_name(name, tensor)
        array = tensor.detach().cpu().contiguous().numpy()
        data = array.astype(_wire_dtype(dtype_name), copy=False).tobytes()
        tensors.append({"name": name, "dtype": dtype_name, "shape": list(array.shape), "data": data})
    return {"version": _check_version(version), "tensors": tensors}


def _decode(name: str, entry: Any, expected: torch.Tensor) -> torch.Tensor:
    if not isinstance(entry, dict) or set(entry) != _TENSOR_KEYS:
        keys = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
        raise WeightsError(f"tensor {name!r}: entry must have exactly the keys {sorted(_TENSOR_KEYS)}, got {keys}")
    dtype_name = _dtype_name(name, expected)
    if entry["dtype"] != dtype_name:
        raise WeightsError(f"tensor {name!r}: dtype {entry['dtype']!r}, model has {dtype_name!r}")
    shape = entry["shape"]
    if not isinstance(shape, (list, tuple)) or not all(isinstance(d, int) and not isinstance(d, bool) for d in shape):
        raise WeightsError(f"tensor {name!r}: shape must be a list of ints, got {shape!r}")
    if list(shape) != list(expected.shape):
        raise WeightsError(f"tensor {name!r}: shape {list(shape)}, model has {list(expected.shape)}")
    data = entry["data"]
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WeightsError(f"tensor {name!r}: data must be bytes, got {type(data).__name__}")
    wire = _wire_dtype(dtype_name)
    want = math.prod(shape) * wire.itemsize
    if len(data) != want:
        raise WeightsError(f"tensor {name!r}: {len(data)} bytes of data, shape {list(shape)} × {dtype_name} needs {want}")
    array = np.frombuffer(data, dtype=wire).astype(wire.newbyteorder("="), copy=True).reshape(shape)
    if array.dtype.kind == "f" and array.size:
        if not np.isfinite(array).all():
            raise WeightsError(f"tensor {name!r}: {int((~np.isfinite(array)).sum())} non-finite values")
        largest = float(np.abs(array).max())
        if largest > MAX_ABS_WEIGHT:
            raise WeightsError(f"tensor {name!r}: a value of magnitude {largest:.3g}, over the {MAX_ABS_WEIGHT:g} a weight may have")
    return torch.from_numpy(array)


def load_named_tensors(model: nn.Module, payload: Any) -> int:
    """Load a `to_named_tensors` payload into ``model``; return its version.

    All-or-nothing: the names must be exactly the model's state-dict keys, and each
    tensor's dtype, shape, byte length and range (finite, within `MAX_ABS_WEIGHT`) must check out, before any
    value is copied. Raises `WeightsError` otherwise, with ``model`` unchanged.
    """
    if not isinstance(payload, dict) or set(payload) != _PAYLOAD_KEYS:
        keys = sorted(payload) if isinstance(payload, dict) else type(payload).__name__
        raise WeightsError(f"payload must have exactly the keys {sorted(_PAYLOAD_KEYS)}, got {keys}")
    version = _check_version(payload["version"])
    entries = payload["tensors"]
    if not isinstance(entries, (list, tuple)):
        raise WeightsError(f"tensors must be a list, got {type(entries).__name__}")
    state = model.state_dict()
    by_name: dict[str, Any] = {}
    for i, entry in enumerate(entries):
        name = entry.get("name") if isinstance(entry, dict) else None
        if not isinstance(name, str):
            raise WeightsError(f"tensors[{i}]: name must be a string, got {name!r}")
        if name in by_name:
            raise WeightsError(f"tensor {name!r}: appears twice")
        by_name[name] = entry
    missing = [n for n in state if n not in by_name]
    unexpected = [n for n in by_name if n not in state]
    if missing or unexpected:
        raise WeightsError(f"tensor names do not match the model: missing {missing[:5]}, unexpected {unexpected[:5]}")
    decoded = {name: _decode(name, by_name[name], expected) for name, expected in state.items()}
    model.load_state_dict(decoded, strict=True)
    return version
