"""Bad messages made from good ones, for the fuzz tests and `benchmarks/faults.py`.

``corrupt(payload, category, pick)`` spoils a valid encoded message in one way;
``pick(n)`` chooses among ``n`` possibilities (a Hypothesis draw, or a seeded
``random.Random().randrange``), so the same picks give the same bytes.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np

from protocol.schema import SCHEMA_VERSION

Pick = Callable[[int], int]

CATEGORIES = ("truncated", "wrong_type", "wrong_shape", "non_finite", "wrong_version",
              "wrong_run", "spoofed_sender")

# What the reason of each category's rejection says (any of them, where one spoiling
# can surface in several ways).
REASONS = {
    "truncated": r"msgpack|missing field|invalid|expected|bytes for shape",
    "wrong_type": r"expected|not allowed|bad shape|data is not bytes|invalid|is not one of",
    "wrong_shape": r"dimensions",
    "non_finite": r"finite|NaN or infinity",
    "wrong_version": r"schema version",
    "wrong_run": r"run",
    "spoofed_sender": r"sender",
}

_WRONG = "\N{UPSIDE-DOWN FACE}"  # a string where a number or an array belongs


def _is_array(value: Any) -> bool:
    return (isinstance(value, list) and len(value) == 3 and isinstance(value[0], str)
            and isinstance(value[1], list) and isinstance(value[2], bytes))


def _fields(body: dict[str, Any]) -> list[str]:
    return sorted(k for k in body if k not in ("v", "kind"))


def corrupt(payload: bytes, category: str, pick: Pick) -> bytes:
    """``payload`` (a valid message) spoiled as ``category`` says."""
    if category == "truncated":
        return payload[:pick(len(payload))]
    body: dict[str, Any] = msgpack.unpackb(payload, raw=False)
    if category == "wrong_type":
        name = _fields(body)[pick(len(_fields(body)))]
        body[name] = 7 if isinstance(body[name], str) else _WRONG
    elif category == "wrong_shape":
        arrays = [k for k in _fields(body) if _is_array(body[k])]
        name = arrays[pick(len(arrays))]
        dtype, shape, data = body[name]
        body[name] = [dtype, [*shape, 1], data]  # the same values, one axis too many
    elif category == "non_finite":
        floats = [k for k in _fields(body) if isinstance(body[k], float)
                  or (_is_array(body[k]) and np.dtype(body[k][0]).kind == "f"
                      and len(body[k][2]))]
        name = floats[pick(len(floats))]
        bad = (np.nan, np.inf, -np.inf)[pick(3)]
        if isinstance(body[name], float):
            body[name] = float(bad)
        else:
            dtype, shape, data = body[name]
            values = np.frombuffer(data, dtype=dtype).copy()
            values[pick(values.size)] = bad
            body[name] = [dtype, shape, values.tobytes()]
    elif category == "wrong_version":
        body["v"] = SCHEMA_VERSION + 1 + pick(100)
    elif category == "wrong_run":
        body["run"] = f"not-{body['run']}"[:64]
    elif category == "spoofed_sender":
        body["sender"] = int(body["sender"]) + 1 + pick(50)
    else:
        raise ValueError(f"unknown category {category!r}")
    return msgpack.packb(body, use_bin_type=True)


def drawn(data: Any) -> Pick:
    """Picks drawn from a Hypothesis ``st.data()`` object."""
    from hypothesis import strategies as st

    return lambda n: data.draw(st.integers(0, n - 1))


def reason_fits(category: str, reason: str) -> bool:
    """Whether a rejection's reason is one a message of ``category`` may get."""
    return re.search(REASONS[category], reason) is not None
