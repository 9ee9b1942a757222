"""msgpack codec: a message is a map with the schema version, its kind and its fields;
numpy arrays travel as ``[dtype, shape, raw bytes]``.

``peek`` reads only a message's kind, sender, timestep and iteration, for routing (a
payload over the size limit is refused before that too); the message must still go
through ``decode`` before anything uses it.

``decode`` raises only ``ProtocolError``, whatever the bytes: too large (refused before
any parsing), truncated, wrong version, unknown kind, missing or extra fields, wrong
types, shapes or dtypes, non-finite numbers.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any, NamedTuple

import msgpack
import numpy as np

from protocol.decoders import NP_DTYPES, fast_decoder
from protocol.errors import ProtocolError
from protocol.messages import MESSAGE_TYPES, Message
from protocol.schema import (
    REQUIRED,
    SCHEMA_VERSION,
    ArraySpec,
    assemble,
    check_finite,
    check_scalar,
    check_shape,
    layout,
    names,
)

MAX_PAYLOAD_BYTES = 64 << 20
MAX_ELEMENTS = 1 << 28


def _pack_array(a: np.ndarray) -> list[Any]:
    a = np.ascontiguousarray(a)
    data = memoryview(a).cast("B") if a.size else b""
    return [a.dtype.str, list(a.shape), data]


def encode(msg: Message) -> bytes:
    """Serialise a (valid) message to bytes."""
    body: dict[str, Any] = {"v": SCHEMA_VERSION, "kind": msg.KIND}
    for f in fields(msg):
        value = getattr(msg, f.name)
        body[f.name] = _pack_array(value) if isinstance(value, np.ndarray) else value
    return msgpack.packb(body, use_bin_type=True)


def _unpack_array(name: str, raw: Any, spec: ArraySpec, dims: dict[str, int]) -> np.ndarray:
    """The array of field ``name`` from its wire form, checked against ``spec`` before a
    byte is read (binding its named dimensions in ``dims``)."""
    if not (raw.__class__ is list and len(raw) == 3):
        raise ProtocolError(f"field {name!r}: expected [dtype, shape, bytes]")
    dtype, shape, data = raw
    if dtype.__class__ is not str or dtype not in spec.dtypes:  # spec dtypes are wire dtypes
        raise ProtocolError(f"field {name!r}: dtype {dtype!r} not allowed here "
                            f"(expected one of {spec.dtypes})")
    if shape.__class__ is not list or len(shape) > 8:
        raise ProtocolError(f"field {name!r}: bad shape {shape!r}")
    count = 1
    for n in shape:
        if n.__class__ is not int or n < 0:  # bool is not int here
            raise ProtocolError(f"field {name!r}: bad shape {shape!r}")
        if n > MAX_ELEMENTS:
            raise ProtocolError(f"field {name!r}: array too large")
        count *= n
    if count > MAX_ELEMENTS:
        raise ProtocolError(f"field {name!r}: array too large")
    check_shape(name, shape, spec, dims)
    if data.__class__ is not bytes:
        raise ProtocolError(f"field {name!r}: data is not bytes")
    dt = NP_DTYPES[dtype]
    if len(data) != count * dt.itemsize:
        raise ProtocolError(f"field {name!r}: {len(data)} bytes for shape {shape} of {dtype}")
    arr = np.frombuffer(data, dtype=dt).reshape(shape)
    if dt.kind == "b" and arr.size and arr.view(np.uint8).max() > 1:
        raise ProtocolError(f"field {name!r}: booleans must be 0 or 1")
    check_finite(name, arr, spec)
    return arr


def decode(payload: bytes | bytearray | memoryview, max_bytes: int = MAX_PAYLOAD_BYTES,
           expect: type | None = None) -> Message:
    """Parse and validate one message. Arrays of the result are read-only views.

    ``expect`` restricts the accepted message type. Each field is checked against its
    spec as it is unpacked, then the class's rules across fields run (``check``): the
    same checks as building the message, without doing the field checks twice.
    """
    size = len(payload)
    if size > max_bytes:
        raise ProtocolError(f"payload of {size} bytes exceeds the limit of {max_bytes}")
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=max_bytes,
                               max_str_len=max_bytes, max_array_len=1 << 20,
                               max_map_len=1 << 10)
    except Exception as err:  # msgpack raises many types for bad bytes
        raise ProtocolError(f"not a msgpack message: {type(err).__name__}") from None
    if not isinstance(body, dict):
        raise ProtocolError("not a message map")
    version = body.pop("v", None)
    if version != SCHEMA_VERSION:
        raise ProtocolError(f"schema version {version!r}, expected {SCHEMA_VERSION}")
    kind = body.pop("kind", None)
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ProtocolError(f"unknown message kind {kind!r}")
    if expect is not None and cls is not expect:
        raise ProtocolError(f"unexpected message kind {kind!r}")
    if not body.keys() <= names(cls):
        extra = body.keys() - names(cls)
        raise ProtocolError(f"unknown field {sorted(map(str, extra))[0]!r} in {kind}")
    try:
        if max_bytes <= MAX_ELEMENTS:  # the fast decoder's condition (protocol.decoders)
            msg = fast_decoder(cls, MAX_ELEMENTS)(body)
            if msg is not None:
                return msg
        return decode_body(cls, body)
    except ProtocolError:
        raise
    except Exception as err:  # validation of odd values must never escape as a crash
        raise ProtocolError(f"invalid {kind}: {type(err).__name__}") from None


def decode_body(cls: type, body: dict[str, Any]) -> Message:
    """The reference check of an unpacked body (its keys known to be fields of ``cls``):
    field by field through the specs, then ``check``; the message, or ``ProtocolError``
    naming the first problem. ``decode`` comes here when its fast decoder says no."""
    dims: dict[str, int] = {}
    values: dict[str, Any] = {}
    for name, spec, default in layout(cls):
        raw = body.get(name, REQUIRED)
        if raw is REQUIRED:
            if default is REQUIRED:
                raise ProtocolError(f"missing field {name!r} in {cls.KIND}")  # type: ignore[attr-defined]
            values[name] = default
        elif spec.__class__ is ArraySpec:
            values[name] = _unpack_array(name, raw, spec, dims)  # type: ignore[arg-type]
        else:
            values[name] = check_scalar(name, raw, spec)  # type: ignore[arg-type]
    msg = assemble(cls, values)
    msg.check(dims)
    return msg


class Header(NamedTuple):
    """What ``peek`` reads of a message: ``t`` is -1 and ``iteration`` 0 where the kind
    has no such field."""

    kind: str
    sender: int
    t: int
    iteration: int


_HEADER_FIELDS = frozenset(("kind", "sender", "t", "iteration"))
# How many header fields a message of each kind has (kind and sender, and t and
# iteration where it has them): peek stops reading there.
_HEADER_COUNT = {kind: 1 + len(names(cls) & _HEADER_FIELDS)
                 for kind, cls in MESSAGE_TYPES.items()}
# The header fields come first in what ``encode`` writes: peek reads them from the
# payload's first bytes, and from the whole payload only if they are not all there.
_PEEK_PREFIX = 512


def _header_fields(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    """The header fields found in a msgpack map; raises msgpack.OutOfData if ``data``
    ends before all those of the message's kind are read (all four, and the map's end,
    for a kind not known)."""
    found: dict[str, Any] = {}
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=max(len(data), 1))
    unpacker.feed(data)
    wanted, unpack = len(_HEADER_FIELDS), unpacker.unpack
    for _ in range(unpacker.read_map_header()):
        key = unpack()
        if key in _HEADER_FIELDS:  # map keys are str or bytes (strict_map_key)
            value = found[key] = unpack()
            if key == "kind" and value.__class__ is str:  # a kind without t or iteration
                wanted = _HEADER_COUNT.get(value, wanted)  # has all its header sooner
            if len(found) == wanted:
                break
        else:
            unpacker.skip()
    return found


def peek(payload: bytes | bytearray | memoryview) -> Header:
    """Read the header fields of a message without unpacking its arrays or validating
    it; raise ``ProtocolError`` when they cannot be read."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds the limit of "
                            f"{MAX_PAYLOAD_BYTES}")
    try:
        try:
            found = _header_fields(memoryview(payload)[:_PEEK_PREFIX])
        except msgpack.OutOfData:
            if len(payload) <= _PEEK_PREFIX:
                raise
            found = _header_fields(payload)
    except Exception as err:  # msgpack raises many types for bad bytes
        raise ProtocolError(f"not a msgpack message: {type(err).__name__}") from None
    kind, sender = found.get("kind"), found.get("sender")
    t, iteration = found.get("t", -1), found.get("iteration", 0)
    if not (kind.__class__ is str and sender.__class__ is int and t.__class__ is int
            and iteration.__class__ is int):
        raise ProtocolError("no readable kind, sender, t and iteration")
    return Header(kind, sender, t, iteration)
