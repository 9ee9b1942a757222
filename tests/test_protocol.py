"""The codec round-trips every message and rejects bad bytes with a reason."""

from __future__ import annotations

import contextlib
import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import ConsensusMsg, ProtocolError, SensorData, decode, encode
from protocol.messages import landmarks_problem, unchecked
from protocol.schema import SCHEMA_VERSION
from tests.factories import agent_config, consensus_msg, random_particles, sensor_data


def _body(payload: bytes) -> dict:
    return msgpack.unpackb(payload, raw=False)


_FIELDS = [f.name for f in dataclasses.fields(ConsensusMsg)]


def _pack(body: dict) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def test_round_trip_keeps_every_field() -> None:
    msg = consensus_msg(random_particles(4, 3), det_ids=np.array([3], np.int32),
                        det=np.array([[5.0, 0.1, -0.2]]), det_has_heading=np.array([True]))
    back = decode(encode(msg))
    assert isinstance(back, ConsensusMsg)
    for name in ("log_w", "poses", "means", "covs", "labels", "counts", "det", "det_ids"):
        np.testing.assert_array_equal(getattr(back, name), getattr(msg, name))
        assert getattr(back, name).dtype == getattr(msg, name).dtype
    assert (back.sender, back.t, back.iteration, back.frame) == (2, 1, 1, 2)
    cfg = agent_config()
    assert decode(encode(cfg)).gate_new == cfg.gate_new


def test_encoded_particle_set_is_close_to_raw_array_bytes() -> None:
    msg = consensus_msg(random_particles(25, 100))
    raw = sum(getattr(msg, f).nbytes for f in ("log_w", "poses", "means", "covs", "labels",
                                                "counts"))
    assert len(encode(msg)) <= 1.05 * raw


@pytest.mark.parametrize("cut", [1, 10, 100, 1000])
def test_truncated_payload_is_rejected(cut: int) -> None:
    payload = encode(sensor_data())
    with pytest.raises(ProtocolError):
        decode(payload[:-cut])


def test_wrong_version_is_rejected() -> None:
    body = _body(encode(sensor_data()))
    body["v"] = SCHEMA_VERSION + 1
    with pytest.raises(ProtocolError, match="schema version"):
        decode(_pack(body))


def test_wrong_shape_is_rejected() -> None:
    body = _body(encode(sensor_data(n_obs=3)))
    body["obs_ids"] = ["<i4", [2], np.zeros(2, np.int32).tobytes()]
    with pytest.raises(ProtocolError, match="dimension Z"):
        decode(_pack(body))
    body = _body(encode(sensor_data(n_obs=3)))
    body["obs"] = ["<f8", [3, 3], np.zeros(9).tobytes()]
    with pytest.raises(ProtocolError, match="'obs'"):
        decode(_pack(body))


def test_byte_count_must_match_shape() -> None:
    body = _body(encode(sensor_data(n_obs=3)))
    body["obs"] = ["<f8", [3, 2], np.zeros(5).tobytes()]
    with pytest.raises(ProtocolError, match="bytes for shape"):
        decode(_pack(body))


def test_nan_is_rejected() -> None:
    ps = random_particles(3, 2)
    ps.means[1, 1, 0] = np.nan
    payload = encode(consensus_msg(random_particles(3, 2)))
    body = _body(payload)
    body["means"] = ["<f8", [3, 2, 2], ps.means.tobytes()]
    with pytest.raises(ProtocolError, match="NaN"):
        decode(_pack(body))
    body = _body(encode(sensor_data()))
    body["time"] = float("inf")
    with pytest.raises(ProtocolError, match="finite"):
        decode(_pack(body))


def test_oversized_payload_is_refused_before_parsing() -> None:
    payload = encode(sensor_data())
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode(payload, max_bytes=len(payload) - 1)
    # Not even valid msgpack: refused on size alone.
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode(b"\xc1" * 100, max_bytes=10)


@pytest.mark.parametrize("field,value,reason", [
    ("t", -1, "below"),
    ("t", True, "expected int"),
    ("time", "soon", "expected float"),
    ("run", 3, "expected str"),
    ("final", 1, "expected bool"),
    ("extra", 1, "unknown field"),
])
def test_wrong_scalar_types_are_rejected(field: str, value: object, reason: str) -> None:
    body = _body(encode(sensor_data()))
    body[field] = value
    with pytest.raises(ProtocolError, match=reason):
        decode(_pack(body))


def test_missing_field_and_unknown_kind_are_rejected() -> None:
    body = _body(encode(sensor_data()))
    del body["obs"]
    with pytest.raises(ProtocolError, match="missing field 'obs'"):
        decode(_pack(body))
    body = _body(encode(sensor_data()))
    body["kind"] = "gossip"
    with pytest.raises(ProtocolError, match="unknown message kind"):
        decode(_pack(body))
    with pytest.raises(ProtocolError, match="unexpected message kind"):
        decode(encode(sensor_data()), expect=ConsensusMsg)


def test_disallowed_dtype_is_rejected() -> None:
    body = _body(encode(sensor_data()))
    body["obs_ids"] = ["|O", [3], b"\0" * 24]
    with pytest.raises(ProtocolError, match="dtype"):
        decode(_pack(body))
    body["obs_ids"] = ["<f8", [3], np.zeros(3).tobytes()]
    with pytest.raises(ProtocolError, match="dtype"):
        decode(_pack(body))


def test_covariance_must_be_positive_definite() -> None:
    ps = random_particles(2, 2)
    ps.covs[0, 1] = [[1.0, 2.0], [2.0, 1.0]]
    with pytest.raises(ProtocolError, match="positive definite"):
        consensus_msg(ps)
    ps = random_particles(2, 2)
    ps.covs[0, 1] = [[1.0, 0.5], [0.0, 1.0]]
    with pytest.raises(ProtocolError, match="symmetric"):
        consensus_msg(ps)


def test_an_unchecked_message_is_validated_where_it_is_decoded() -> None:
    ps = random_particles(2, 2)
    good = consensus_msg(ps)
    values = {name: getattr(good, name) for name in _FIELDS}
    same = unchecked(ConsensusMsg, **values)
    assert encode(same) == encode(good)
    ps.covs[0, 1] = [[1.0, 2.0], [2.0, 1.0]]  # not positive definite
    bad = unchecked(ConsensusMsg, **{**values, "covs": ps.covs})  # no check here
    with pytest.raises(ProtocolError, match="positive definite"):
        decode(encode(bad))
    del values["change"]
    with pytest.raises(TypeError, match="missing \\['change'\\]"):
        unchecked(ConsensusMsg, **values)


def test_semantic_checks_on_sensor_data() -> None:
    with pytest.raises(ProtocolError, match="own neighbour"):
        sensor_data(robot=2, nbrs=(2,))
    with pytest.raises(ProtocolError, match="nbr_strength"):
        sensor_data(nbrs=(2,), nbr_strength=np.array([1.5]))
    assert isinstance(sensor_data(nbrs=(2, 3)), SensorData)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2000))
def test_garbage_only_ever_raises_protocol_error(data: bytes) -> None:
    with contextlib.suppress(ProtocolError):
        decode(data)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_mutated_valid_messages_only_raise_protocol_error(data: st.DataObject) -> None:
    payload = bytearray(encode(consensus_msg(random_particles(3, 2))))
    for _ in range(data.draw(st.integers(1, 5))):
        i = data.draw(st.integers(0, len(payload) - 1))
        payload[i] = data.draw(st.integers(0, 255))
    with contextlib.suppress(ProtocolError):
        decode(bytes(payload))


_PROBLEMS = ["none", "nan mean", "inf cov", "asym", "not pd", "bad label", "empty nan"]


@settings(max_examples=120, deadline=None)
@given(st.integers(0, 10_000), st.lists(st.sampled_from(_PROBLEMS), min_size=1, max_size=2),
       st.sampled_from(["<f8", "<f4"]))
def test_compiled_landmark_check_finds_what_the_numpy_reference_finds(
        seed: int, problems: list[str], dtype: str) -> None:
    """One or two slots spoiled, each in its own way: both checks name the same
    problem (the reference's first kind of problem, wherever its slot is)."""
    pytest.importorskip("numba")
    rng = np.random.default_rng(seed)
    ps = random_particles(int(rng.integers(1, 6)), int(rng.integers(1, 6)), seed=seed)
    ps.labels[rng.random(ps.labels.shape) < 0.3] = -1
    means, covs = ps.means.astype(dtype), ps.covs.astype(dtype)
    for problem in problems:
        i, s = int(rng.integers(ps.n)), int(rng.integers(ps.labels.shape[1]))
        ps.labels[i, s] = max(int(ps.labels[i, s]), 0)
        covs[i, s] = np.eye(2)
        if problem == "nan mean":
            means[i, s, 1] = np.nan
        elif problem == "inf cov":
            covs[i, s, 1, 0] = np.inf
        elif problem == "asym":
            covs[i, s, 0, 1] += 0.5
        elif problem == "not pd":
            covs[i, s] = [[1.0, 2.0], [2.0, 1.0]]
        elif problem == "bad label":
            ps.labels[i, s] = -2
        elif problem == "empty nan":  # not finite even where no landmark is
            ps.labels[i, s] = -1
            covs[i, s, 0, 0] = np.nan
    found = landmarks_problem(means, covs, ps.labels, compiled=True)
    assert found == landmarks_problem(means, covs, ps.labels, compiled=False)
    if problems == ["none"]:
        assert found is None
