"""Model weights as named tensors, the only form in which weights cross the wire.

The learner turns its model into a plain payload with ``to_named_tensors(model,
version)`` — ``{"version": int, "tensors": [{"name", "dtype", "shape", "data"}]}``,
data being the tensor's little-endian raw bytes — which any codec (msgpack) can
carry without pickle; with ``bf16=True`` float32 tensors go as bfloat16, half the
bytes, each value rounded to 8 significant bits. An actor calls
``check_named_tensors(model, payload)``: it checks every field of every tensor against
the actor's own model and raises `WeightsError` naming the offending tensor, or
returns `NamedTensors`, the values as views of the received bytes (no copy), which
`NamedTensors.load_into(model)` then copies into the model's own parameters and buffers
in place (bfloat16 widened back to float32). `load_named_tensors` does both, so a bad
or mismatched payload leaves the model that is driving untouched. A floating-point
value is out of range when it is not finite or its magnitude passes `MAX_ABS_WEIGHT`,
found in one pass over each tensor (its minimum and maximum: NaN fails both
comparisons). `fingerprint` summarises an architecture (names, dtypes, shapes) so two
processes can tell cheaply whether they agree.
"""

from __future__ import annotations

import hashlib
import math
import sys
import warnings
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

_DTYPES: dict[str, torch.dtype] = {
    "float16": torch.float16,
    "bfloat16": torch.bfloat16,
    "float32": torch.float32,
    "float64": torch.float64,
    "int8": torch.int8,
    "int16": torch.int16,
    "int32": torch.int32,
    "int64": torch.int64,
    "uint8": torch.uint8,
    "bool": torch.bool,
}
_DTYPE_NAMES = {dtype: name for name, dtype in _DTYPES.items()}
_NARROWED = {torch.float32: torch.bfloat16}
"""What ``bf16=True`` sends a model's tensor of a dtype as; an actor takes either for such a tensor."""
_PAYLOAD_KEYS = {"version", "tensors"}
MAX_ABS_WEIGHT = 1e3
"""The largest magnitude a weight may have. PyTorch's initial weights are at most 1 in
magnitude (uniform within ±1/sqrt(fan-in), GroupNorm's scale 1) and trained ones here stay
near 0.1; Adam moves a weight by about lr per step, so at the default lr (3e-4) drifting
to 1e3 would take millions of gradient steps. A value past it is a corrupted or forged
tensor, and multiplied through eight layers it overflows float32 into inf and NaN."""
_TENSOR_KEYS = {"name", "dtype", "shape", "data"}

# The checked tensors are views of the received bytes, which nothing writes to: torch's
# warning that such a view could write to an immutable buffer says nothing here.
warnings.filterwarnings("ignore", message="The given buffer is not writable", category=UserWarning)


class WeightsError(ValueError):
    """A weights payload that does not fit the model it was meant for."""


def _dtype_name(name: str, tensor: torch.Tensor) -> str:
    try:
        return _DTYPE_NAMES[tensor.dtype]
    except KeyError:
        raise WeightsError(f"tensor {name!r}: dtype {tensor.dtype} has no wire form") from None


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


def to_named_tensors(model: nn.Module, version: int, bf16: bool = False) -> dict[str, Any]:
    """Every state-dict entry of ``model`` as (name, dtype, shape, little-endian bytes); float32 ones as bfloat16 if ``bf16``."""
    tensors = []
    for name, tensor in model.state_dict().items():
        _dtype_name(name, tensor)  # a dtype with no wire form is refused whether or not it would be narrowed
        tensor = tensor.detach().cpu().contiguous()
        if bf16 and tensor.dtype in _NARROWED:
            tensor = tensor.to(_NARROWED[tensor.dtype])
        tensors.append({"name": name, "dtype": _DTYPE_NAMES[tensor.dtype], "shape": list(tensor.shape), "data": _wire_bytes(tensor)})
    return {"version": _check_version(version), "tensors": tensors}


def _wire_bytes(tensor: torch.Tensor) -> bytes:
    """The little-endian bytes of a contiguous CPU tensor."""
    raw = tensor.reshape(-1).view(torch.uint8)
    if sys.byteorder == "big":
        raw = raw.view(-1, tensor.element_size()).flip(1)
    return raw.numpy().tobytes()


def _wire_view(data, dtype: torch.dtype, shape: list[int]) -> torch.Tensor:
    """The tensor in little-endian ``data``: a view of those bytes (no copy) on a little-endian host."""
    if len(data) == 0:
        return torch.empty(shape, dtype=dtype)
    if sys.byteorder == "little":
        return torch.frombuffer(data, dtype=dtype).view(shape)
    raw = torch.frombuffer(bytearray(data), dtype=torch.uint8)  # a big-endian host: each value's bytes reversed, a copy
    return raw.view(-1, dtype.itemsize).flip(1).contiguous().view(dtype).view(shape)


@dataclass(frozen=True)
class NamedTensors:
    """Weights that passed `check_named_tensors`: the version and each state-dict entry's values, by name,
    in the dtype they came in (views of the received bytes)."""

    version: int
    tensors: dict[str, torch.Tensor]

    @classmethod
    def copy_of(cls, model: nn.Module, version: int) -> NamedTensors:
        """``model``'s current values (a copy), to put back later."""
        return cls(version, {name: tensor.clone() for name, tensor in model.state_dict().items()})

    def load_into(self, model: nn.Module) -> None:
        """Copy the values into ``model``'s own parameters and buffers, in place: each keeps its identity and memory."""
        with torch.no_grad():
            for name, target in model.state_dict().items():
                target.copy_(self.tensors[name])  # widens bfloat16 to the model's float32


def _check_tensor(name: str, entry: Any, expected: torch.Tensor) -> torch.Tensor:
    if not isinstance(entry, dict) or set(entry) != _TENSOR_KEYS:
        keys = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
        raise WeightsError(f"tensor {name!r}: entry must have exactly the keys {sorted(_TENSOR_KEYS)}, got {keys}")
    dtype_name = _dtype_name(name, expected)
    accepted = {dtype_name} | ({_DTYPE_NAMES[_NARROWED[expected.dtype]]} if expected.dtype in _NARROWED else set())
    if entry["dtype"] not in accepted:
        raise WeightsError(f"tensor {name!r}: dtype {entry['dtype']!r}, model has {dtype_name!r}")
    shape = entry["shape"]
    if not isinstance(shape, (list, tuple)) or not all(isinstance(d, int) and not isinstance(d, bool) for d in shape):
        raise WeightsError(f"tensor {name!r}: shape must be a list of ints, got {shape!r}")
    if list(shape) != list(expected.shape):
        raise WeightsError(f"tensor {name!r}: shape {list(shape)}, model has {list(expected.shape)}")
    data = entry["data"]
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WeightsError(f"tensor {name!r}: data must be bytes, got {type(data).__name__}")
    dtype = _DTYPES[entry["dtype"]]
    want = math.prod(shape) * dtype.itemsize
    if memoryview(data).nbytes != want:
        raise WeightsError(f"tensor {name!r}: {memoryview(data).nbytes} bytes of data, shape {list(shape)} × {entry['dtype']} needs {want}")
    tensor = _wire_view(data, dtype, list(shape))
    if tensor.is_floating_point() and tensor.numel():
        low, high = (float(v) for v in torch.aminmax(tensor))
        if not (low >= -MAX_ABS_WEIGHT and high <= MAX_ABS_WEIGHT):  # NaN fails both
            raise WeightsError(f"tensor {name!r}: {_range_problem(tensor)}")
    return tensor


def _range_problem(tensor: torch.Tensor) -> str:
    finite = torch.isfinite(tensor)
    if not bool(finite.all()):
        return f"{int((~finite).sum())} non-finite values"
    return f"a value of magnitude {float(tensor.abs().max()):.3g}, over the {MAX_ABS_WEIGHT:g} a weight may have"


def check_named_tensors(model: nn.Module, payload: Any) -> NamedTensors:
    """A `to_named_tensors` payload, checked against ``model``, whose values are left untouched.

    The names must be exactly the model's state-dict keys, and each tensor's dtype (the
    model's, or bfloat16 for a float32 one), shape, byte length and range (finite, within
    `MAX_ABS_WEIGHT`) must check out. Raises `WeightsError` otherwise.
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
    return NamedTensors(version, {name: _check_tensor(name, by_name[name], expected) for name, expected in state.items()})


def load_named_tensors(model: nn.Module, payload: Any) -> int:
    """Load a `to_named_tensors` payload into ``model``, in place; return its version.

    All-or-nothing: every check of `check_named_tensors` passes before any value is
    copied. Raises `WeightsError` otherwise, with ``model`` unchanged.
    """
    weights = check_named_tensors(model, payload)
    weights.load_into(model)
    return weights.version
