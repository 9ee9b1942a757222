"""Per-class decoders written out from the schemas, for speed.

``protocol.codec.decode`` checks an unpacked message field by field through the specs:
at a dozen arrays per consensus state, that walk through spec objects and helper calls
costs more than the unpacking. ``fast_decoder(cls)`` is the same check with every spec
written into the code (as ``dataclasses`` writes ``__init__``): one function per class,
no loops over specs, no calls but numpy's.

A fast decoder says only yes (the message) or no (None). On no, ``decode`` runs the
spec walk, which is the reference and gives the reason. So the fast one may refuse
more than the reference (it refuses an int given for a float, which the reference
takes as that float), never less: whatever it accepts, the reference accepts as the
same message, as the tests check. Its callers keep the payload limit at most
``max_elements`` bytes, so that matching the byte count bounds an array's size.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np

from protocol.schema import (
    MAX_STRING,
    REQUIRED,
    WIRE_DTYPES,
    ArraySpec,
    ScalarSpec,
    assemble,
    check_scalar,
    layout,
)

NP_DTYPES = {d: np.dtype(d) for d in WIRE_DTYPES}


def _scalar_lines(v: str, spec: ScalarSpec, const: Callable[[Any], str]) -> list[str]:
    """Lines that return None unless ``v`` passes ``spec`` (as plain msgpack gives it)."""
    kind = spec.kind
    if kind is tuple:  # rare (lists of strings in the final summaries): the reference
        return [f"try: {v} = _check_scalar('', {v}, {const(spec)})",
                "except Exception: return None"]
    if kind is float:
        test = f"{v}.__class__ is not float or not _isfinite({v})"
    elif kind is str:
        test = f"{v}.__class__ is not str or len({v}) > {MAX_STRING}"
        if spec.choices is not None:
            test += f" or {v} not in {const(spec.choices)}"
    else:  # int, bool: the classes themselves (a bool is no int here)
        test = f"{v}.__class__ is not {kind.__name__}"
    if spec.low is not None:
        test += f" or {v} < {spec.low!r}"
    if spec.high is not None:
        test += f" or {v} > {spec.high!r}"
    return [f"if {test}: return None"]


def _array_lines(v: str, spec: ArraySpec, bound: set[str], max_elements: int,
                 const: Callable[[Any], str]) -> list[str]:
    """Lines that return None unless ``v`` (a raw [dtype, shape, bytes]) passes ``spec``
    and set ``v`` to the array; named dimensions are ``dim_<name>`` variables."""
    lines = [f"if {v}.__class__ is not list or len({v}) != 3: return None",
             f"_dt, _sh, _data = {v}"]
    if len(spec.dtypes) == 1:
        (dt,) = spec.dtypes
        lines.append(f"if _dt != {dt!r}: return None")
        size, np_dt = str(NP_DTYPES[dt].itemsize), const(NP_DTYPES[dt])
    else:
        lines.append(f"if _dt not in {spec.dtypes!r}: return None")
        size, np_dt = "_SIZES[_dt]", "_NP[_dt]"
    lines.append(f"if _sh.__class__ is not list or len(_sh) != {len(spec.shape)}: "
                 "return None")
    count = []
    for axis, want in enumerate(spec.shape):
        d = f"_d{axis}"
        lines.append(f"{d} = _sh[{axis}]")
        if isinstance(want, int):
            lines.append(f"if {d}.__class__ is not int or {d} != {want}: return None")
        elif want in bound:
            lines.append(f"if {d}.__class__ is not int or {d} != dim_{want}: return None")
        else:
            bound.add(want)
            lines.append(f"if {d}.__class__ is not int or not 0 <= {d} <= {max_elements}: "
                         "return None")
            lines.append(f"dim_{want} = {d}")
        count.append(d)
    lines.append(f"if _data.__class__ is not bytes or len(_data) != "
                 f"{' * '.join([*count, size])}: return None")
    lines.append(f"{v} = _ndarray(_sh, {np_dt}, _data)")  # read-only, as bytes are
    kinds = {NP_DTYPES[dt].kind for dt in spec.dtypes}
    if spec.finite and "f" in kinds:
        test = f"_data and not _np_isfinite({v}).all()"
        if kinds != {"f"}:
            test = f"{v}.dtype.kind == 'f' and {test}"
        lines.append(f"if {test}: return None")
    if "b" in kinds:
        lines.append(f"if {v}.size and {v}.view(_u8).max() > 1: return None")
    return lines


@cache
def fast_decoder(cls: type, max_elements: int) -> Callable[[dict[str, Any]], Any]:
    """The decoder of message class ``cls``: an unpacked body (without version and kind,
    its keys known to be field names) to the message, its ``check`` passed, or None.

    Arrays are read-only views of the body's bytes; ``check`` may raise
    ``ProtocolError`` with its reason, as in the reference.
    """
    consts: dict[str, Any] = {}

    def const(value: Any) -> str:
        name = f"_c{len(consts)}"
        consts[name] = value
        return name

    body, bound, names = [], set(), []
    for i, (name, spec, default) in enumerate(layout(cls)):
        v = f"f{i}"
        names.append((name, v))
        body.append(f"{v} = body.get({name!r}, _REQUIRED)")
        # Only scalars have defaults (schema.array gives none), so every dimension is
        # bound by a field that is always there.
        checks = (_array_lines(v, spec, bound, max_elements, const)
                  if isinstance(spec, ArraySpec) else _scalar_lines(v, spec, const))
        if default is REQUIRED:
            body.append(f"if {v} is _REQUIRED: return None")
            body.extend(checks)
        else:
            body += [f"if {v} is _REQUIRED: {v} = {const(default)}", "else:",
                     *("    " + line for line in checks)]
    values = ", ".join(f"{name!r}: {v}" for name, v in names)
    dims = ", ".join(f"{d!r}: dim_{d}" for d in sorted(bound))
    body.append(f"msg = _assemble(_cls, {{{values}}})")
    body.append(f"msg.check({{{dims}}})")
    body.append("return msg")
    source = "def decode_fast(body):\n" + "".join(f"    {line}\n" for line in body)
    namespace: dict[str, Any] = {
        **consts, "_cls": cls, "_REQUIRED": REQUIRED, "_assemble": assemble,
        "_check_scalar": check_scalar, "_isfinite": math.isfinite,
        "_np_isfinite": np.isfinite, "_ndarray": np.ndarray, "_u8": np.uint8,
        "_SIZES": {d: t.itemsize for d, t in NP_DTYPES.items()}, "_NP": NP_DTYPES}
    exec(compile(source, f"<decoder of {cls.__name__}>", "exec"), namespace)
    return namespace["decode_fast"]

