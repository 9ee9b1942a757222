"""The per-class decoders (``protocol.decoders``) against the reference check
(``protocol.codec.decode_body``): every valid message of every kind comes out of the
fast one as the reference makes it, a spoiled one is never accepted where the
reference refuses it, and ``decode`` gives the reference's reason either way."""

from __future__ import annotations

from collections.abc import Callable
from functools import cache
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cslam.driver import LocalNetwork
from protocol import ConsensusDone, ProtocolError, decode, encode
from protocol.accounting import Ledger
from protocol.codec import MAX_ELEMENTS as MAX
from protocol.codec import decode_body
from protocol.decoders import fast_decoder
from protocol.messages import MESSAGE_TYPES, Metrics, RunEvent
from tests.factories import report_msg, scenario_text
from tests.fuzz import CATEGORIES, _is_array, corrupt, drawn
from tests.test_live_units import control
from world.scenario import parse_scenario
from world.simulation import World

I32 = np.int32


def _capture(handle: Callable[..., list[Any]], into: list[bytes]) -> Callable[..., list[Any]]:
    def wrapped(*args: Any) -> list[Any]:
        sends = handle(*args)
        into.extend(s.payload for s in sends)
        return sends
    return wrapped


@cache
def valid_payloads() -> tuple[bytes, ...]:
    """Encoded messages of every kind: those of two short runs in one process (full and
    compact encoding), and the few kinds only the runtime makes."""
    out: list[bytes] = []
    for encoding in ("full", "compact"):
        text = scenario_text(robots=2, steps=25).replace(
            "iterations = 5", f'iterations = 5\nencoding = "{encoding}"')
        world = World(parse_scenario(text, "small.toml"), "t")
        out += [encode(world.info()), *(encode(world.agent_config(k)) for k in world.robot_ids)]
        net = LocalNetwork([world.agent_config(k) for k in world.robot_ids])
        for agent in net.agents.values():
            agent.handle = _capture(agent.handle, out)  # type: ignore[method-assign]
        while (ws := world.step()) is not None:
            out += [encode(ws.truth), *(encode(m) for m in ws.sensor.values())]
            net.step(ws.sensor)
    ledger = Ledger()
    ledger.sent([2], "consensus", 100)
    out += [encode(control()), encode(report_msg()), encode(ledger.stats("t", "agent", 1, [])),
            encode(ConsensusDone(run="t", sender=1, t=3, iteration=2)),
            encode(RunEvent(run="t", sender=0, record='{"kind": "drop", "robots": [1, 2]}')),
            encode(Metrics(run="t", sender=0, timesteps=np.array([4], I32),
                           robots=np.array([2], I32), map_error=np.array([np.nan]),
                           pose_error=np.array([0.5]), coverage=np.array([9], I32)))]
    return tuple(out)


def _kind_and_body(payload: bytes) -> tuple[type, dict[str, Any]]:
    body = msgpack.unpackb(payload, raw=False)
    del body["v"]
    return MESSAGE_TYPES[body.pop("kind")], body


def same_message(a: Any, b: Any) -> bool:
    if type(a) is not type(b):
        return False
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if not (isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape
                    and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
                    and not x.flags.writeable):
                return False
        elif type(x) is not type(y) or x != y:
            return False
    return True


def test_the_payloads_cover_every_kind() -> None:
    kinds = {_kind_and_body(p)[0] for p in valid_payloads()}
    assert kinds == set(MESSAGE_TYPES.values())


def test_every_valid_message_comes_out_of_its_fast_decoder_as_the_reference_makes_it(
        ) -> None:
    for payload in valid_payloads():
        cls, body = _kind_and_body(payload)
        fast = fast_decoder(cls, MAX)(dict(body))
        assert fast is not None, cls.KIND
        assert same_message(fast, decode_body(cls, dict(body))), cls.KIND


def _reference(cls: type, body: dict[str, Any]) -> Any:
    """The reference's message, or the text of its ``ProtocolError`` (any other error,
    which ``decode`` reports as invalid, as ``Exception``)."""
    try:
        return decode_body(cls, body)
    except ProtocolError as err:
        return str(err)
    except Exception:  # the odd value decode turns into "invalid"
        return Exception


# The version is decode's to check, before a decoder is chosen.
_SPOILS = (*(c for c in CATEGORIES if c != "wrong_version"), "int_for_float", "dimension",
           "dtype", "missing", "empty", "bool")


def applies(payload: bytes, how: str) -> bool:
    """Whether ``payload`` has what spoiling it as ``how`` needs (an array to reshape, a
    float to make infinite)."""
    body = msgpack.unpackb(payload, raw=False)
    values = [v for k, v in body.items() if k not in ("v", "kind")]
    arrays = [v for v in values if _is_array(v)]
    if how == "wrong_shape":
        return bool(arrays)
    if how == "non_finite":
        return (any(isinstance(v, float) for v in values)
                or any(np.dtype(a[0]).kind == "f" and a[2] for a in arrays))
    if how == "bool":
        return any(a[0] == "|b1" and a[2] for a in arrays)
    return True


def spoil(payload: bytes, how: str, pick: Callable[[int], int]) -> bytes:
    """``payload`` spoiled in one way: the fuzz categories, and a few that reach the
    fast decoder's own checks (an int for a float, one dimension changed, another
    dtype, a field left out, an array emptied, a boolean neither 0 nor 1)."""
    if how in CATEGORIES:
        return corrupt(payload, how, pick)
    body = msgpack.unpackb(payload, raw=False)
    names = sorted(k for k in body if k not in ("v", "kind"))
    arrays = [k for k in names if isinstance(body[k], list) and len(body[k]) == 3
              and isinstance(body[k][1], list)]
    if how == "int_for_float":
        floats = [k for k in names if isinstance(body[k], float)] or names
        body[floats[pick(len(floats))]] = pick(5) - 1
    elif how == "missing":
        del body[names[pick(len(names))]]
    elif how == "bool":
        name = next(k for k in arrays if body[k][0] == "|b1" and body[k][2])
        data = bytearray(body[name][2])
        data[pick(len(data))] = 2 + pick(254)
        body[name][2] = bytes(data)
    elif arrays:
        name = arrays[pick(len(arrays))]
        dtype, shape, data = body[name]
        if how == "dimension" and shape:
            shape[pick(len(shape))] += pick(3) - 1
        elif how == "dtype":
            dtype = ("<f8", "<f4", "<i8", "<i4", "<i2", "|u1", "|b1", "<u8")[pick(8)]
        elif how == "empty":
            shape, data = [0] * len(shape), b""
        body[name] = [dtype, shape, data]
    return msgpack.packb(body, use_bin_type=True)


@settings(max_examples=400, deadline=None)
@given(st.data())
def test_the_fast_decoder_never_accepts_what_the_reference_refuses(
        data: st.DataObject) -> None:
    payloads = valid_payloads()
    payload = payloads[data.draw(st.integers(0, len(payloads) - 1))]
    how = data.draw(st.sampled_from(_SPOILS))
    assume(applies(payload, how))
    bad = spoil(payload, how, drawn(data))
    try:
        cls, body = _kind_and_body(bad)
    except Exception:  # not a map of a known kind: decode's own checks
        return
    if not body.keys() <= set(cls.__dataclass_fields__):
        return
    reference = _reference(cls, dict(body))
    try:
        fast = fast_decoder(cls, MAX)(dict(body))
    except ProtocolError as err:  # from the class's check: the reference's reason
        assert reference == str(err)
        return
    if fast is not None:
        assert same_message(fast, reference), (how, reference)
    try:
        got: Any = decode(bad)
    except ProtocolError as err:
        got = str(err)
    if isinstance(reference, str):
        assert got == reference
    elif reference is Exception:
        assert isinstance(got, str) and got.startswith("invalid")
    else:
        assert same_message(got, reference)


def test_an_int_where_a_float_belongs_is_taken_as_that_float() -> None:
    payload = next(p for p in valid_payloads() if _kind_and_body(p)[0].KIND == "consensus")
    cls, body = _kind_and_body(payload)
    body["change"] = 2
    assert fast_decoder(cls, MAX)(dict(body)) is None  # the fast one leaves it ...
    msg = decode(msgpack.packb({"v": 1, "kind": cls.KIND, **body}, use_bin_type=True))
    assert msg.change == 2.0 and type(msg.change) is float  # ... to the reference


@pytest.mark.parametrize("field", ["det", "det_ids", "means"])
def test_an_empty_array_with_a_dimension_over_the_limit_is_refused(field: str) -> None:
    """Also where the byte count matches (no bytes for no particles): the dimension
    itself is refused, before the particle set is found empty."""
    payload = next(p for p in valid_payloads() if _kind_and_body(p)[0].KIND == "consensus")
    body = msgpack.unpackb(payload, raw=False)
    if field == "means":
        for name in ("log_w", "poses", "means", "covs", "labels", "counts"):
            body[name][1][0], body[name][2] = 0, b""
            if name not in ("log_w", "poses"):  # (N, M, ...): M over the limit
                body[name][1][1] = MAX + 1
    else:
        dtype, shape, _ = body[field]
        body[field] = [dtype, [MAX + 1, *shape[1:]], b""]
    with pytest.raises(ProtocolError, match=f"field '{field}': array too large"):
        decode(msgpack.packb(body, use_bin_type=True))
