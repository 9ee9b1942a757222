"""The compact encoding: float32 landmarks, three covariance entries, label tables and
deltas against a base the receivers hold."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents import kernels
from agents.compact import CHANGE_M, CompactCodec, decode, delta_flags, encode
from agents.consensus import align_labels
from agents.particles import ParticleSet
from protocol import ConsensusCompact, ProtocolError
from protocol import decode as decode_bytes
from protocol import encode as encode_bytes
from tests.factories import consensus_msg, random_particles


def same_maps(a: ParticleSet, b: ParticleSet, atol: float) -> None:
    """Each particle holds the same labels with the same values (any slot order)."""
    for i in range(a.n):
        la, lb = a.labels[i], b.labels[i]
        assert sorted(la[la >= 0].tolist()) == sorted(lb[lb >= 0].tolist())
        for lab in la[la >= 0]:
            sa, sb = np.nonzero(la == lab)[0][0], np.nonzero(lb == lab)[0][0]
            np.testing.assert_allclose(a.means[i, sa], b.means[i, sb], atol=atol)
            np.testing.assert_allclose(a.covs[i, sa], b.covs[i, sb], atol=atol, rtol=1e-6)


def test_a_full_set_round_trips_to_float32_precision() -> None:
    ps = random_particles(6, 5, seed=1)
    lm = encode(ps, None)
    assert lm.ent_rows.tolist() == [5] * 6 and lm.rem_label.size == 0
    assert lm.ent_means.dtype == np.float32 and lm.ent_covs.shape == (30, 3)
    back = decode(ps.log_w, ps.poses, lm, None)
    same_maps(ps, back, atol=1e-4)
    np.testing.assert_array_equal(back.log_w, ps.log_w)


def test_a_delta_carries_only_what_changed_and_follows_resampling() -> None:
    ps = random_particles(6, 5, seed=2)
    base = decode(ps.log_w, ps.poses, encode(ps, None), None)  # what receivers hold
    ps.mark()
    ps.select(np.array([3, 3, 0, 1, 5, 5]))  # resampling moves rows
    ps.means[0, 2] += 0.5  # one landmark moved in particle 0 (a copy of old row 3)
    ps.delete(ps.labels == 4)  # label 4 dropped everywhere
    ps.insert(np.array([2]), np.array([[1.0, 2.0]]), np.eye(2)[None], np.array([77]))
    lm = encode(ps, base)
    np.testing.assert_array_equal(lm.ancestry, [3, 3, 0, 1, 5, 5])
    assert lm.ent_rows.sum() == 2  # the moved landmark and the new one
    assert lm.rem_rows.tolist() == [1] * 6  # label 4 from every row
    rebuilt = decode(ps.log_w, ps.poses, lm, base)
    same_maps(ps, rebuilt, atol=1e-4)


def test_changes_below_the_threshold_are_not_sent() -> None:
    ps = random_particles(3, 4, seed=3)
    base = decode(ps.log_w, ps.poses, encode(ps, None), None)
    ps.mark()
    ps.means += 1e-5
    assert encode(ps, base).ent_rows.sum() == 0


def test_compact_message_validates_and_is_a_fraction_of_the_full_one() -> None:
    ps = random_particles(25, 100, seed=4)
    full = consensus_msg(ps)
    codec = CompactCodec(2)
    msg = codec.outgoing(full, ps.copy(), receivers=[1])
    assert isinstance(decode_bytes(encode_bytes(msg)), ConsensusCompact)
    assert len(encode_bytes(msg)) < 0.45 * len(encode_bytes(full))
    # The receiver rebuilds the full state.
    rebuilt = CompactCodec(1).incoming(msg)
    same_maps(ps, ParticleSet(rebuilt.log_w, rebuilt.poses, rebuilt.means.copy(),
                              rebuilt.covs.copy(), rebuilt.labels.copy(),
                              rebuilt.counts.copy()), atol=1e-3)


def test_codecs_agree_on_bases_through_acknowledgements() -> None:
    """A sends to B; once B's messages say it holds A's state, A sends deltas."""
    a_ps, b_ps = random_particles(5, 6, seed=5), random_particles(5, 6, seed=6)
    a, b = CompactCodec(1), CompactCodec(2)
    m1 = a.outgoing(consensus_msg(a_ps, sender=1, iteration=1), a_ps, [2])
    assert m1.base_t == -1  # B holds nothing of A's yet
    b.incoming(m1)
    reply = b.outgoing(consensus_msg(b_ps, sender=2, iteration=1), b_ps, [1])
    assert (reply.acks_from.tolist(), reply.acks_it.tolist()) == ([1], [1])
    a.incoming(reply)
    a_ps.means[0, 0] += 1.0
    m2 = a.outgoing(consensus_msg(a_ps, sender=1, iteration=2), a_ps, [2])
    assert (m2.base_t, m2.base_iteration) == (1, 1) and m2.ent_rows.sum() == 1
    state = b.incoming(m2)
    np.testing.assert_allclose(state.means[0, 0], a_ps.means[0, 0], atol=1e-4)
    # A receiver without the base refuses the delta with a reason.
    with pytest.raises(ProtocolError, match="not held"):
        CompactCodec(3).incoming(m2)


@pytest.mark.skipif(not kernels.AVAILABLE, reason="numba is not installed")
@settings(max_examples=80, deadline=None)
@given(st.integers(0, 10_000))
def test_the_delta_kernel_flags_what_numpy_flags(seed: int) -> None:
    """A base (the receivers' state, float32 values) and a set descended from it: some
    rows drawn twice, labels dropped and added, landmarks moved by less than, exactly
    and more than the threshold as it travels, covariances that float32 leaves
    singular, counts beyond what a byte holds."""
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(1, 6)), int(rng.integers(1, 7))
    base = random_particles(n, m, seed=seed)
    base.means = base.means.astype(np.float32).astype(np.float64)
    base.labels[rng.random((n, m)) < 0.2] = -1
    ps = random_particles(n, m + 2, seed=seed + 1)
    ps.origin = rng.integers(0, n, n)
    ps.labels = np.where(rng.random((n, m + 2)) < 0.2, -1, rng.integers(0, m + 2, (n, m + 2)))
    for i in range(n):  # unique labels per row, most of them the base row's
        row = base.labels[ps.origin[i]]
        ps.labels[i] = -1
        for s, lab in enumerate(rng.permutation(np.r_[row[row >= 0], [m, m + 1]])):
            if rng.random() < 0.8:
                ps.labels[i, s] = lab
    base.counts = rng.integers(0, 400, base.labels.shape).astype(np.int16)
    ps.counts = rng.integers(0, 400, ps.labels.shape).astype(np.int16)
    singular = [[1.0, 1.0], [1.0, 1.0 + 1e-9]]  # float32 makes it singular: widened
    for i in range(n):
        b = ps.origin[i]
        for s in np.nonzero(ps.labels[i] >= 0)[0]:
            hit = np.nonzero(base.labels[b] == ps.labels[i, s])[0]
            if hit.size and rng.random() < 0.7:  # near the base's value
                k = hit[0]
                step = rng.choice([0.0, 0.5 * CHANGE_M, 3e-3])
                ps.means[i, s] = base.means[b, k] + step * rng.choice([-1, 1])
                if rng.random() < 0.2:  # moved by the threshold exactly, as float32 has it
                    base.means[b, k, 0] = 0.0
                    ps.means[i, s, 0] = float(np.float32(CHANGE_M))
                ps.covs[i, s] = base.covs[b, k] * rng.choice([1.0, 1.0005, 1.01])
                if rng.random() < 0.2:  # the off-diagonal entry alone
                    scale = base.covs[b, k, 0, 0] + base.covs[b, k, 1, 1]
                    ps.covs[i, s] = base.covs[b, k]
                    ps.covs[i, s, 0, 1] = ps.covs[i, s, 1, 0] = (
                        base.covs[b, k, 0, 1] + rng.choice([0.5e-3, 2e-3]) * scale)
                ps.counts[i, s] = rng.choice([base.counts[b, k], 255, 300])
                if rng.random() < 0.2:
                    base.covs[b, k] = singular
                    ps.covs[i, s] = np.array(singular) * rng.choice([1.0, 1.00001])
            elif rng.random() < 0.2:
                ps.covs[i, s] = singular
    ancestry = ps.origin.astype(np.int32)
    base_labels = base.labels[ancestry]
    align = align_labels(ps.labels, base_labels)
    want = delta_flags(ps, base, ancestry, base_labels, align, compiled=False)
    got = delta_flags(ps, base, ancestry, base_labels, align, compiled=True)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
