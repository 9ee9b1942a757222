"""Declarative message schemas: field specs, and validation of a built message.

Every message is a frozen, slotted dataclass whose fields carry a spec in their metadata.
Validation runs when a message is built (locally or by the decoder), so a message that
exists is a valid message; the one exception, ``messages.unchecked``, builds a message a
process makes of its own state to send, which every receiver's decoder validates.
Array shapes are written with symbolic dimensions ("N", "M") that must agree across the
fields of one message.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields
from functools import cache
from typing import Any, TypeVar

import numpy as np

from protocol.errors import ProtocolError

SCHEMA_VERSION = 1

M = TypeVar("M")

MAX_STRING = 1 << 20  # characters in a string field

# dtype strings allowed on the wire: little-endian, fixed width, no objects.
WIRE_DTYPES = frozenset({"<f8", "<f4", "<i8", "<i4", "<i2", "|i1", "|u1", "|b1"})


@dataclass(frozen=True, slots=True)
class ArraySpec:
    """Allowed dtypes and shape of one array field; shape entries are ints or dim names."""

    dtypes: tuple[str, ...]
    shape: tuple[int | str, ...]
    finite: bool = True


@dataclass(frozen=True, slots=True)
class ScalarSpec:
    """Type and bounds of one scalar field."""

    kind: type
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None


def array(*dtypes: str, shape: tuple[int | str, ...], finite: bool = True) -> Any:
    """A dataclass field holding a numpy array of one of ``dtypes`` and ``shape``."""
    for dt in dtypes:
        assert dt in WIRE_DTYPES, dt
    return field(metadata={"spec": ArraySpec(tuple(dtypes), shape, finite)})


def scalar(kind: type, *, low: float | None = None, high: float | None = None,
           choices: tuple[str, ...] | None = None, default: Any = None) -> Any:
    """A dataclass field holding an int, float, bool or str with optional bounds."""
    meta = {"spec": ScalarSpec(kind, low, high, choices)}
    if default is None:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def strings(default: tuple[str, ...] = ()) -> Any:
    """A dataclass field holding a tuple of strings."""
    return field(default=default, metadata={"spec": ScalarSpec(tuple)})


def check_scalar(name: str, value: Any, spec: ScalarSpec) -> Any:
    """``value`` checked against ``spec`` and normalised (a list of strings becomes a
    tuple, an int given for a float a float); raises ``ProtocolError``."""
    kind = spec.kind
    if kind is tuple:
        if isinstance(value, list):
            value = tuple(value)
        if not isinstance(value, tuple) or not all(isinstance(s, str) for s in value):
            raise ProtocolError(f"field {name!r}: expected a list of strings")
        return value
    if kind is bool:
        if not isinstance(value, bool | np.bool_):
            raise ProtocolError(f"field {name!r}: expected bool, got {type(value).__name__}")
        return bool(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise ProtocolError(f"field {name!r}: expected int, got {type(value).__name__}")
        value = int(value)
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, float | int | np.floating | np.integer):
            raise ProtocolError(f"field {name!r}: expected float, got {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            raise ProtocolError(f"field {name!r}: not a finite number")
    elif kind is str:
        if not isinstance(value, str):
            raise ProtocolError(f"field {name!r}: expected str, got {type(value).__name__}")
        if spec.choices is not None and value not in spec.choices:
            raise ProtocolError(f"field {name!r}: {value!r} is not one of {spec.choices}")
        if len(value) > MAX_STRING:
            raise ProtocolError(f"field {name!r}: string too long")
        return value
    if spec.low is not None and value < spec.low:
        raise ProtocolError(f"field {name!r}: {value} is below {spec.low}")
    if spec.high is not None and value > spec.high:
        raise ProtocolError(f"field {name!r}: {value} is above {spec.high}")
    return value


def check_shape(name: str, shape: tuple[int, ...] | list[int], spec: ArraySpec,
                dims: dict[str, int]) -> None:
    """``shape`` (of non-negative ints) against ``spec``, binding its named dimensions in
    ``dims``; raises ``ProtocolError``."""
    if len(shape) != len(spec.shape):
        raise ProtocolError(f"field {name!r}: expected {len(spec.shape)} dimensions, got "
                            f"shape {tuple(shape)}")
    for axis, want in enumerate(spec.shape):
        got = shape[axis]
        if want.__class__ is int:
            if got != want:
                raise ProtocolError(f"field {name!r}: axis {axis} has size {got}, expected {want}")
        elif dims.setdefault(want, got) != got:  # type: ignore[arg-type]
            raise ProtocolError(f"field {name!r}: dimension {want} is {got} here but "
                                f"{dims[want]} elsewhere")  # type: ignore[index]


def check_finite(name: str, value: np.ndarray, spec: ArraySpec) -> None:
    """Raise ``ProtocolError`` if ``spec`` wants finite values and ``value`` has others."""
    if spec.finite and value.dtype.kind == "f" and value.size and not np.isfinite(value).all():
        raise ProtocolError(f"field {name!r}: contains NaN or infinity")


def _check_array(name: str, value: Any, spec: ArraySpec, dims: dict[str, int]) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        raise ProtocolError(f"field {name!r}: expected an array, got {type(value).__name__}")
    if value.dtype.str not in spec.dtypes:
        raise ProtocolError(f"field {name!r}: dtype {value.dtype.str} not in {spec.dtypes}")
    check_shape(name, value.shape, spec, dims)
    check_finite(name, value, spec)
    return value


REQUIRED = object()  # the default of a field that has none


@cache
def layout(cls: type) -> tuple[tuple[str, ArraySpec | ScalarSpec, Any], ...]:
    """Each field of a message class, in order: its name, its spec and its default
    (``REQUIRED`` if it has none)."""
    return tuple((f.name, f.metadata["spec"],
                  REQUIRED if f.default is MISSING else f.default) for f in fields(cls))


@cache
def names(cls: type) -> frozenset[str]:
    """The field names of a message class."""
    return frozenset(name for name, _, _ in layout(cls))


def assemble(cls: type[M], values: dict[str, Any]) -> M:
    """A message of ``cls`` with these field values (every field), set as they are:
    no validation and no ``check``."""
    msg = object.__new__(cls)
    for name, value in values.items():
        object.__setattr__(msg, name, value)
    return msg


def validate(msg: Any) -> dict[str, int]:
    """Check every field of a message against its spec; return the bound dimensions.

    Scalars are normalised in place (ints given for floats become floats). Raises
    ``ProtocolError`` naming the first bad field.
    """
    dims: dict[str, int] = {}
    for name, spec, _ in layout(type(msg)):
        value = getattr(msg, name)
        if isinstance(spec, ArraySpec):
            _check_array(name, value, spec, dims)
        else:
            clean = check_scalar(name, value, spec)
            if clean is not value:
                object.__setattr__(msg, name, clean)
    return dims


class Validated:
    """Base of the message dataclasses: a message is checked when built, field by field
    against the specs (``validate``) and then by its class's own rules across fields
    (``check``). ``protocol.codec.decode`` checks the fields as it unpacks them and
    then calls ``check``."""

    __slots__ = ()

    def __post_init__(self) -> None:
        self.check(validate(self))

    def check(self, dims: dict[str, int]) -> None:
        """Rules across fields, beyond each field's spec (``dims``: the dimensions the
        fields bound); raises ``ProtocolError``. None by default."""

