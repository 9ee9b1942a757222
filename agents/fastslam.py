"""Vectorised FastSLAM 1.0 (paper (13)-(16)): sample the motion model, associate each
observation per particle by maximum likelihood, update the landmark EKFs, weigh the
particles in the log domain and resample when the effective sample size drops.

All functions work on every particle at once; shapes use N particles, W candidate
landmark slots and Z observations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents import kernels
from agents.particles import COUNT_MAX, ParticleSet, find_slots, mint_labels
from agents.resampling import effective_sample_size, resample, uniforms
from agents.se2 import wrap_angle
from protocol.messages import AgentConfig

_EPS = 1e-9


@dataclass(frozen=True, slots=True)
class FilterParams:
    """The filter's models and thresholds (from the run's AgentConfig)."""

    motion_model: str
    wheelbase: float
    sigma_v: float
    sigma_turn: float
    R: np.ndarray  # observation noise, shape (2, 2): range, bearing
    sensor_range: float
    sensor_fov: float
    gate_known: float
    gate_new: float
    known: bool
    resample_ess: float
    resampler: str  # "systematic" or "stratified"
    proposal: str = "fastslam1"  # or "fastslam2"
    detect_prob: float = 1.0  # chance that a landmark in range and view is measured
    kernels: bool = kernels.AVAILABLE  # compiled loops where they apply (1.0, fusion)

    @classmethod
    def from_config(cls, cfg: AgentConfig) -> FilterParams:
        return cls(
            motion_model=cfg.motion_model,
            wheelbase=cfg.wheelbase,
            sigma_v=cfg.sigma_v,
            sigma_turn=cfg.sigma_turn,
            R=np.diag([cfg.sigma_range**2, cfg.sigma_bearing**2]),
            sensor_range=cfg.sensor_range,
            sensor_fov=cfg.sensor_fov,
            gate_known=cfg.gate_known,
            gate_new=cfg.gate_new,
            known=cfg.association == "known",
            resample_ess=cfg.resample_ess,
            resampler=cfg.resampler,
            proposal=cfg.proposal,
            detect_prob=cfg.detect_prob,
        )

    @property
    def log_p0(self) -> float:
        """Log-likelihood charged for an observation no landmark explains: that of an
        innovation on the association gate under the bare sensor noise."""
        return float(-0.5 * self.gate_known - 0.5 * np.log(np.linalg.det(2 * np.pi * self.R)))

    @property
    def sighting_weight(self) -> int:
        """Existence evidence of a sighting, in misses (unknown association): the
        smallest integer >= 1 and >= 2 (1 - p) / p for the detection probability p, so
        that a landmark that is there gains evidence in view, by (1 - p) per timestep
        on average (a miss costs 1). 1 for a sensor that never misses."""
        p = self.detect_prob
        return max(1, math.ceil(2.0 * (1.0 - p) / p - 1e-9))


# --- motion -----------------------------------------------------------------------------

def predict(poses: np.ndarray, dts: np.ndarray, controls: np.ndarray, p: FilterParams,
            rng: np.random.Generator) -> np.ndarray:
    """Sample x_t ~ p(x_t | x_t-1, u_t) (13) through all control steps of a timestep,
    each control step with its own noise draw.

    poses : shape (N, 3);  dts : shape (S,);  controls : shape (S, 2)  ->  shape (N, 3)
    """
    if dts.shape[0] == 0:
        return poses
    # float32 draws: twice as fast, and noise needs no more precision.
    noise = rng.standard_normal((poses.shape[0], dts.shape[0], 2), dtype=np.float32)
    v = controls[None, :, 0] + p.sigma_v * noise[..., 0]  # (N, S)
    turn = controls[None, :, 1] + p.sigma_turn * noise[..., 1]
    return integrate(poses, v, turn, dts, p)[0]


def integrate(poses: np.ndarray, v: np.ndarray, turn: np.ndarray, dts: np.ndarray,
              p: FilterParams) -> tuple[np.ndarray, np.ndarray]:
    """Drive every particle through a sequence of controls. The heading change of a step
    depends on the controls only, so the sequence is integrated with cumulative sums.
    Bicycle (37): x += v dt cos(G + th), th += v dt sin(G) / h. Unicycle: x += v dt cos th,
    th += w dt.

    poses : shape (N, 3);  v, turn : shape (N, S) or (S,);  dts : shape (S,)
    ->  final poses (N, 3), and the direction of travel at each step (N, S)
    """
    if p.motion_model == "bicycle":
        dth = v * dts * np.sin(turn) / p.wheelbase
        offset = turn
    else:
        dth = turn * dts
        offset = 0.0
    dth = np.broadcast_to(dth, (poses.shape[0], dts.shape[0]))
    cum = np.cumsum(dth, axis=1)
    course = poses[:, 2:3] + cum - dth + offset  # heading at each step's start, plus steer
    step = v * dts
    out = np.empty_like(poses)
    out[:, 0] = poses[:, 0] + (step * np.cos(course)).sum(axis=1)
    out[:, 1] = poses[:, 1] + (step * np.sin(course)).sum(axis=1)
    out[:, 2] = wrap_angle(poses[:, 2] + cum[:, -1])
    return out, course


def predict_moments(poses: np.ndarray, dts: np.ndarray, controls: np.ndarray,
                    p: FilterParams) -> tuple[np.ndarray, np.ndarray]:
    """Mean (noise-free controls) and covariance (linearised, all control steps' noise)
    of the predicted poses: the motion prior of the FastSLAM 2.0 proposal.

    poses : shape (N, 3);  dts : shape (S,);  controls : shape (S, 2)
    ->  mean shape (N, 3), covariance shape (N, 3, 3)
    """
    n = poses.shape[0]
    floor = 1e-9 * np.eye(3)  # keeps the covariance invertible without controls or noise
    if dts.shape[0] == 0:
        return poses.copy(), np.broadcast_to(floor, (n, 3, 3)).copy()
    v, turn = controls[:, 0], controls[:, 1]
    mean, course = integrate(poses, v, turn, dts, p)
    c, s = np.cos(course), np.sin(course)  # (N, S)
    step = v * dts
    # Sums over the later steps, sum_{s' > s} v dt sin/cos(course): how a heading change
    # at step s moves the end position.
    tail_s = np.cumsum((step * s)[:, ::-1], axis=1)[:, ::-1] - step * s
    tail_c = np.cumsum((step * c)[:, ::-1], axis=1)[:, ::-1] - step * c
    J = np.zeros((n, 3, 2 * dts.shape[0]))  # d(final pose) / d(v_s, turn_s)
    if p.motion_model == "bicycle":
        dth_dv = dts * np.sin(turn) / p.wheelbase
        dth_dg = v * dts * np.cos(turn) / p.wheelbase
        J[:, 0, 0::2] = dts * c - dth_dv * tail_s
        J[:, 1, 0::2] = dts * s + dth_dv * tail_c
        J[:, 2, 0::2] = dth_dv
        J[:, 0, 1::2] = -step * s - dth_dg * tail_s
        J[:, 1, 1::2] = step * c + dth_dg * tail_c
        J[:, 2, 1::2] = dth_dg
    else:
        J[:, 0, 0::2] = dts * c
        J[:, 1, 0::2] = dts * s
        J[:, 0, 1::2] = -dts * tail_s
        J[:, 1, 1::2] = dts * tail_c
        J[:, 2, 1::2] = dts
    noise = np.tile([p.sigma_v**2, p.sigma_turn**2], dts.shape[0])
    cov = (J * noise) @ np.swapaxes(J, 1, 2) + floor
    return mean, 0.5 * (cov + np.swapaxes(cov, 1, 2))


# --- measurement model -------------------------------------------------------------------

def observation_model(poses: np.ndarray, means: np.ndarray, covs: np.ndarray,
                      R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted range-bearing (38), its Jacobian wrt the landmark, and the innovation
    covariance S = H Sigma H^T + R (27).

    poses : shape (..., 3);  means : shape (..., 2);  covs : shape (..., 2, 2)
    ->  zhat : shape (..., 2);  H : shape (..., 2, 2);  S : shape (..., 2, 2)
    """
    dx = means[..., 0] - poses[..., 0]
    dy = means[..., 1] - poses[..., 1]
    q = np.maximum(dx * dx + dy * dy, _EPS)  # guard a landmark on top of the robot
    r = np.sqrt(q)
    zhat = np.stack([r, wrap_angle(np.arctan2(dy, dx) - poses[..., 2])], axis=-1)
    a, b, c, d = dx / r, dy / r, -dy / q, dx / q
    H = np.empty((*dx.shape, 2, 2))
    H[..., 0, 0], H[..., 0, 1], H[..., 1, 0], H[..., 1, 1] = a, b, c, d
    # S = H Sigma H^T + R, written out (stacked 2x2 matmuls are slow in numpy).
    sxx, sxy, syy = covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 1]
    u0, u1 = a * sxx + b * sxy, a * sxy + b * syy  # first row of H Sigma
    w0, w1 = c * sxx + d * sxy, c * sxy + d * syy  # second row
    S = np.empty((*dx.shape, 2, 2))
    S[..., 0, 0] = u0 * a + u1 * b + R[0, 0]
    S[..., 0, 1] = S[..., 1, 0] = u0 * c + u1 * d + R[0, 1]
    S[..., 1, 1] = w0 * c + w1 * d + R[1, 1]
    return zhat, H, S


def _mul(A: tuple[np.ndarray, ...], B: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Product of batches of 2x2 matrices given as (m00, m01, m10, m11) components."""
    a00, a01, a10, a11 = A
    b00, b01, b10, b11 = B
    return (a00 * b00 + a01 * b10, a00 * b01 + a01 * b11,
            a10 * b00 + a11 * b10, a10 * b01 + a11 * b11)


def _t(A: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    return A[0], A[2], A[1], A[3]


def ekf_update(poses: np.ndarray, means: np.ndarray, covs: np.ndarray, z: np.ndarray,
               R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One EKF update per (particle, landmark, observation) triple, Joseph form, written
    out per matrix entry (stacked 2x2 matmuls are slow in numpy).

    poses : shape (K, 3);  means : shape (K, 2);  covs : shape (K, 2, 2);  z : shape (K, 2)
    ->  new means (K, 2), new covariances (K, 2, 2), log-likelihoods (K,) of z (24)
    """
    zhat, H2, S2 = observation_model(poses, means, covs, R)
    H = (H2[:, 0, 0], H2[:, 0, 1], H2[:, 1, 0], H2[:, 1, 1])
    s00, s01, s11 = S2[:, 0, 0], S2[:, 0, 1], S2[:, 1, 1]
    det = s00 * s11 - s01 * s01
    S_inv = (s11 / det, -s01 / det, -s01 / det, s00 / det)
    P = (covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 0], covs[:, 1, 1])
    gain = _mul(_mul(P, _t(H)), S_inv)  # K = Sigma H^T S^-1
    nu_r = z[:, 0] - zhat[:, 0]
    nu_b = wrap_angle(z[:, 1] - zhat[:, 1])
    new_means = np.empty_like(means)
    new_means[:, 0] = means[:, 0] + gain[0] * nu_r + gain[1] * nu_b
    new_means[:, 1] = means[:, 1] + gain[2] * nu_r + gain[3] * nu_b
    KH = _mul(gain, H)
    A = (1.0 - KH[0], -KH[1], -KH[2], 1.0 - KH[3])
    Rc = (R[0, 0], R[0, 1], R[1, 0], R[1, 1])
    J = _mul(_mul(A, P), _t(A))  # Joseph form: A Sigma A^T + K R K^T stays PD
    KRK = _mul(_mul(gain, Rc), _t(gain))
    new_covs = np.empty_like(covs)
    new_covs[:, 0, 0] = J[0] + KRK[0]
    new_covs[:, 0, 1] = new_covs[:, 1, 0] = 0.5 * (J[1] + J[2] + KRK[1] + KRK[2])
    new_covs[:, 1, 1] = J[3] + KRK[3]
    # log N(nu; 0, S) (24)
    d2 = S_inv[0] * nu_r * nu_r + 2 * S_inv[1] * nu_r * nu_b + S_inv[3] * nu_b * nu_b
    loglik = -0.5 * d2 - 0.5 * np.log((2 * np.pi) ** 2 * det)
    return new_means, new_covs, loglik


def init_landmarks(poses: np.ndarray, z: np.ndarray, R: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """New landmarks from observations: m = x + r (cos(th + b), sin(th + b)),
    Sigma = G R G^T with G the Jacobian of m wrt (r, b).

    poses : shape (K, 3);  z : shape (K, 2)  ->  means (K, 2), covs (K, 2, 2)
    """
    a = poses[:, 2] + z[:, 1]
    c, s = np.cos(a), np.sin(a)
    means = poses[:, :2] + z[:, :1] * np.stack([c, s], axis=-1)
    G = np.empty((z.shape[0], 2, 2))
    G[:, 0, 0] = c
    G[:, 0, 1] = -z[:, 0] * s
    G[:, 1, 0] = s
    G[:, 1, 1] = z[:, 0] * c
    covs = G @ R @ np.swapaxes(G, -1, -2)
    return means, 0.5 * (covs + np.swapaxes(covs, -1, -2))


# --- data association -------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Association:
    """Per particle and observation: the slot it updates (-1: none), whether it creates a
    new landmark, and, per candidate slot, whether it lies near an observation that no
    landmark took (for the existence counters).

    slot, new : shape (N, Z);  cols : shape (W,) candidate slots;  near : shape (N, W)
    """

    slot: np.ndarray
    new: np.ndarray
    cols: np.ndarray
    near: np.ndarray


def assign_one_to_one(score: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Per particle, observations take candidates one to one, the best-scoring pair
    first (greedy): an observation whose best candidate went to a better-scoring
    observation takes its next best one, if any is left.

    score : shape (N, Z, W), lower is better, inf where not allowed;  cols : shape (W,)
    ->  slot, shape (N, Z): the chosen column of ``cols``, -1 for none
    """
    n, z_count, w_count = score.shape
    slot = np.full((n, z_count), -1)
    left = score.copy()
    rows = np.arange(n)
    for _ in range(min(z_count, w_count)):
        z_idx, w_idx = np.divmod(left.reshape(n, -1).argmin(axis=1), w_count)
        ok = np.isfinite(left[rows, z_idx, w_idx])
        if not ok.any():
            break
        r, z_idx, w_idx = rows[ok], z_idx[ok], w_idx[ok]
        slot[r, z_idx] = cols[w_idx]
        left[r, z_idx, :] = np.inf
        left[r, :, w_idx] = np.inf
    return slot


def associate_unknown(ps: ParticleSet, obs: np.ndarray, p: FilterParams,
                      pose_cov: np.ndarray | None = None) -> Association:
    """Per-particle maximum-likelihood association (15) with two gates: observations
    update landmarks whose Mahalanobis distance is below ``gate_known``, one to one, the
    most likely pair first (``assign_one_to_one``: one landmark is seen once a scan, so
    an observation whose best landmark a likelier one took takes its next best); an
    observation creates a landmark when every distance exceeds ``gate_new``; it is
    ignored when it lies between the gates, or when every landmark within
    ``gate_known`` of it went to likelier observations. With ``pose_cov`` (the FastSLAM
    2.0 motion prior) the pose's uncertainty is part of the innovation covariance:
    S += G P G^T.

    obs : shape (Z, 2);  pose_cov : shape (N, 3, 3) or None
    """
    n, z_count = ps.n, obs.shape[0]
    width = ps.width
    # Candidates: slots that are within sensor range (plus a margin) of some particle.
    margin = max(5.0 * np.sqrt(p.R[0, 0]), 0.1 * p.sensor_range)
    reach2 = (p.sensor_range + margin) ** 2
    if p.kernels and pose_cov is None:
        f = kernels.slam()
        cols, valid = f.candidates(ps.poses, ps.means, ps.labels, width, reach2)
        if cols.size == 0 or z_count == 0:
            return _nothing_to_associate(n, z_count, cols)
        slot, gated, min_d2, near = f.gate_unknown(
            ps.poses, ps.means, ps.covs, cols, valid, obs, p.R[0, 0], p.R[0, 1], p.R[1, 1],
            p.gate_known, p.gate_new)
        return Association(slot, ~gated & (min_d2 > p.gate_new), cols, near)
    d = ps.means[:, :width] - ps.poses[:, None, :2]
    near_range = (ps.labels[:, :width] >= 0) & ((d * d).sum(-1) < reach2)
    cols = np.nonzero(near_range.any(axis=0))[0]
    if cols.size == 0 or z_count == 0:
        return _nothing_to_associate(n, z_count, cols)
    valid = near_range[:, cols]  # (N, W)
    zhat, H, S = observation_model(ps.poses[:, None, :], ps.means[:, cols], ps.covs[:, cols],
                                   p.R)
    s00, s01, s11 = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
    if pose_cov is not None:
        G = np.zeros((*H.shape[:2], 2, 3))  # d h / d pose
        G[..., :2] = -H
        G[..., 1, 2] = -1.0
        GPG = G @ pose_cov[:, None] @ np.swapaxes(G, -1, -2)
        s00, s01, s11 = s00 + GPG[..., 0, 0], s01 + GPG[..., 0, 1], s11 + GPG[..., 1, 1]
    det = s00 * s11 - s01 * s01
    # Innovations of every observation against every candidate, per particle: (N, Z, W).
    nu_r = obs[None, :, None, 0] - zhat[:, None, :, 0]
    nu_b = wrap_angle(obs[None, :, None, 1] - zhat[:, None, :, 1])
    d2 = ((s11 / det)[:, None] * nu_r * nu_r - (2 * s01 / det)[:, None] * nu_r * nu_b
          + (s00 / det)[:, None] * nu_b * nu_b)
    d2[~np.broadcast_to(valid[:, None, :], d2.shape)] = np.inf
    # Maximum likelihood: minimise d2 + log|S| among the gated candidates.
    score = np.where(d2 < p.gate_known, d2 + np.log(det)[:, None, :], np.inf)
    slot = assign_one_to_one(score, cols)
    gated = np.isfinite(score).any(axis=2)
    new = ~gated & (d2.min(axis=2) > p.gate_new)
    # Near an observation that no landmark took: it may have been this one, seen badly.
    # One that another landmark took explains no second one (a copy of that landmark).
    near = ((d2 < p.gate_new) & (slot < 0)[:, :, None]).any(axis=1)  # (N, W)
    return Association(slot, new, cols, near)


def _nothing_to_associate(n: int, z_count: int, cols: np.ndarray) -> Association:
    """No candidate or no observation: every observation makes a new landmark."""
    return Association(np.full((n, z_count), -1), np.ones((n, z_count), bool), cols,
                       np.zeros((n, cols.size), bool))


def associate_known(ps: ParticleSet, obs_ids: np.ndarray) -> Association:
    """Known association: an observation updates the slot labelled with its id, or
    creates it."""
    slot = find_slots(ps.labels[:, :ps.width], obs_ids.astype(np.int64))
    empty = np.zeros(0, dtype=np.intp)
    return Association(slot, slot < 0, empty, np.zeros((ps.n, 0), bool))


# --- the observation step ---------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class ObserveStats:
    associated: int  # (particle, observation) pairs that updated a landmark
    created: int  # landmarks created over all particles
    deleted: int  # landmarks removed by the existence counters


def associate(ps: ParticleSet, obs: np.ndarray, obs_ids: np.ndarray, p: FilterParams,
              pose_cov: np.ndarray | None = None) -> Association:
    """Per-particle data association at the particles' current poses."""
    return associate_known(ps, obs_ids) if p.known else associate_unknown(ps, obs, p, pose_cov)


def observe(ps: ParticleSet, obs: np.ndarray, obs_ids: np.ndarray, p: FilterParams,
            robot: int, t: int) -> ObserveStats:
    """FastSLAM 1.0 update, in place, with one timestep's observations: associate, update
    the landmark EKFs, weigh (14), create new landmarks, and (unknown association) drop
    landmarks that were expected but not seen often enough.

    obs : shape (Z, 2) range, bearing;  obs_ids : shape (Z,) true ids (known mode)
    """
    return update_map(ps, associate(ps, obs, obs_ids, p), obs, obs_ids, p, robot, t,
                      weigh=True)


def update_map(ps: ParticleSet, assoc: Association, obs: np.ndarray, obs_ids: np.ndarray,
               p: FilterParams, robot: int, t: int, weigh: bool) -> ObserveStats:
    """Apply an association at the particles' poses: EKF updates, new landmarks,
    existence counts and, if ``weigh``, the FastSLAM 1.0 weights (14)."""
    if p.kernels and not p.known:
        associated, deleted = _compiled_unknown_update(ps, assoc, obs, p, weigh)
    else:
        associated, deleted = _update_map(ps, assoc, obs, p, weigh)
    new_n, new_z = np.nonzero(assoc.new)
    if new_n.size:
        means, covs = init_landmarks(ps.poses[new_n], obs[new_z], p.R)
        labels = obs_ids[new_z].astype(np.int64) if p.known else mint_labels(robot, t, new_z)
        ps.insert(new_n, means, covs, labels, 1 if p.known else p.sighting_weight)
    return ObserveStats(associated, int(new_n.size), deleted)


def _update_map(ps: ParticleSet, assoc: Association, obs: np.ndarray, p: FilterParams,
                weigh: bool) -> tuple[int, int]:
    """``update_map`` but new landmarks, with numpy (the reference of the kernel);
    returns the number of updates and of deleted landmarks."""
    n_idx, z_idx = np.nonzero(assoc.slot >= 0)
    cols = assoc.slot[n_idx, z_idx]
    loglik = np.zeros(0)
    if n_idx.size:
        means, covs, loglik = ekf_update(ps.poses[n_idx], ps.means[n_idx, cols],
                                         ps.covs[n_idx, cols], obs[z_idx], p.R)
        ps.means[n_idx, cols] = means
        ps.covs[n_idx, cols] = covs
    if weigh:
        # w_t = w_t-1 p(z_t | x_t, m) (14), in logs; an unexplained observation costs p0.
        gain = np.zeros(ps.n)
        np.add.at(gain, n_idx, loglik)
        ps.log_w = ps.log_w + gain + _unexplained(p, obs.shape[0], n_idx, ps.n)
        ps.normalise()

    deleted = 0
    if not p.known and assoc.cols.size:
        deleted = _update_existence(ps, assoc, n_idx, cols, p)
    return int(n_idx.size), deleted


def _compiled_unknown_update(ps: ParticleSet, assoc: Association, obs: np.ndarray,
                             p: FilterParams, weigh: bool) -> tuple[int, int]:
    """``_update_map`` after unknown association through the compiled kernel: the same
    arithmetic in one pass over the particles' slots."""
    R = p.R
    dead, associated = kernels.slam().update_unknown(
        ps.poses, ps.means, ps.covs, ps.labels, ps.counts, ps.log_w, assoc.slot, assoc.cols,
        assoc.near, obs, R[0, 0], R[0, 1], R[1, 0], R[1, 1], weigh, p.log_p0,
        p.sighting_weight, COUNT_MAX, (0.9 * p.sensor_range) ** 2, 0.45 * p.sensor_fov)
    if weigh:
        ps.normalise()
    if not dead.any():
        return associated, 0
    mask = np.zeros(ps.labels.shape, dtype=bool)
    mask[:, assoc.cols] = dead
    ps.delete(mask)
    return associated, int(dead.sum())


def _unexplained(p: FilterParams, z_count: int, n_idx: np.ndarray, n: int) -> np.ndarray:
    """Log weight charged per particle for the observations it associated with nothing
    (unknown association only: with known ids every particle sees the same new ones)."""
    if p.known:
        return np.zeros(n)
    return p.log_p0 * (z_count - np.bincount(n_idx, minlength=n))


def observe_fastslam2(ps: ParticleSet, dts: np.ndarray, controls: np.ndarray,
                      obs: np.ndarray, obs_ids: np.ndarray, p: FilterParams,
                      rng: np.random.Generator, robot: int, t: int) -> ObserveStats:
    """FastSLAM 2.0 (Montemerlo et al. 2003): the pose is drawn from a proposal refined
    by the observations, then the map is updated at the drawn pose.

    With the motion prior N(x̂, P) and, per associated observation, the innovation
    nu = z - h(x̂, m), its pose Jacobian G and covariance S = H Sigma H^T + R:
        A = P^-1 + sum G^T S^-1 G,  b = sum G^T S^-1 nu,  x ~ N(x̂ + A^-1 b, A^-1),
    and the weight is the likelihood of all innovations under the predicted pose,
    N(nu; 0, G P G^T + S), here through the matrix determinant lemma and Woodbury:
        log w += -1/2 (sum nu^T S^-1 nu - b^T A^-1 b) - 1/2 (sum log|2 pi S| + log|P| + log|A|).

    dts : shape (S,);  controls : shape (S, 2);  obs : shape (Z, 2);  obs_ids : shape (Z,)
    """
    mean, P = predict_moments(ps.poses, dts, controls, p)
    ps.poses = mean
    assoc = associate(ps, obs, obs_ids, p, P)
    n_idx, z_idx = np.nonzero(assoc.slot >= 0)
    cols = assoc.slot[n_idx, z_idx]
    P_inv = np.linalg.inv(P)
    A = P_inv.copy()
    b = np.zeros((ps.n, 3))
    quad = np.zeros(ps.n)
    logdet_S = np.zeros(ps.n)
    if n_idx.size:
        zhat, H, S = observation_model(mean[n_idx], ps.means[n_idx, cols],
                                       ps.covs[n_idx, cols], p.R)
        nu = obs[z_idx] - zhat
        nu[:, 1] = wrap_angle(nu[:, 1])
        G = np.zeros((n_idx.size, 2, 3))  # d h / d pose
        G[:, :, :2] = -H
        G[:, 1, 2] = -1.0
        S_inv = np.linalg.inv(S)
        GtS = np.swapaxes(G, 1, 2) @ S_inv  # (K, 3, 2)
        np.add.at(A, n_idx, GtS @ G)
        np.add.at(b, n_idx, (GtS @ nu[:, :, None])[:, :, 0])
        np.add.at(quad, n_idx, np.einsum("ki,kij,kj->k", nu, S_inv, nu))
        np.add.at(logdet_S, n_idx, np.log(np.linalg.det(2 * np.pi * S)))
    cov = np.linalg.inv(A)
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    shift = (cov @ b[:, :, None])[:, :, 0]
    drawn = mean + shift + (np.linalg.cholesky(cov) @ rng.standard_normal((ps.n, 3, 1)))[..., 0]
    drawn[:, 2] = wrap_angle(drawn[:, 2])
    _, logdet_P = np.linalg.slogdet(P)
    _, logdet_A = np.linalg.slogdet(A)
    loglik = -0.5 * (quad - (b * shift).sum(axis=1)) - 0.5 * (logdet_S + logdet_P + logdet_A)
    ps.log_w = ps.log_w + loglik + _unexplained(p, obs.shape[0], n_idx, ps.n)
    ps.normalise()
    ps.poses = drawn
    return update_map(ps, assoc, obs, obs_ids, p, robot, t, weigh=False)


def _update_existence(ps: ParticleSet, assoc: Association, n_idx: np.ndarray,
                      cols: np.ndarray, p: FilterParams) -> int:
    """Count ``p.sighting_weight`` for a landmark seen, -1 for one expected in view (well
    inside range and field of view) but not seen nor near an observation that no landmark
    took; delete it below zero."""
    c = assoc.cols
    seen = np.zeros((ps.n, ps.capacity), dtype=bool)
    seen[n_idx, cols] = True
    d = ps.means[:, c] - ps.poses[:, None, :2]
    rng2 = (d * d).sum(-1)
    bearing = wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - ps.poses[:, 2:3])
    in_view = ((ps.labels[:, c] >= 0) & (rng2 < (0.9 * p.sensor_range) ** 2)
               & (np.abs(bearing) < 0.45 * p.sensor_fov))
    missed = in_view & ~seen[:, c] & ~assoc.near
    counts = ps.counts[:, c].astype(np.int32) + p.sighting_weight * seen[:, c] - missed
    ps.counts[:, c] = np.minimum(counts, COUNT_MAX)
    dead = np.zeros_like(seen)
    dead[:, c] = counts < 0
    ps.delete(dead)
    return int(dead.sum())


def resample_if_needed(ps: ParticleSet, p: FilterParams, rng: np.random.Generator,
                       force: bool = False) -> bool:
    """Resample when the effective sample size falls below ``resample_ess * N``."""
    w = ps.weights()
    if not force and effective_sample_size(w) >= p.resample_ess * ps.n:
        return False
    ps.select(_draw(w, p, rng))
    return True


def _draw(weights: np.ndarray, p: FilterParams, rng: np.random.Generator) -> np.ndarray:
    """The resampling indices: compiled where the kernels run, else numpy's (the same)."""
    if p.kernels:
        return kernels.slam().resample(weights, uniforms(p.resampler, weights.shape[0], rng))
    return resample(p.resampler, weights, rng)


def slam_step(ps: ParticleSet, dts: np.ndarray, controls: np.ndarray, obs: np.ndarray,
              obs_ids: np.ndarray, p: FilterParams, rng: np.random.Generator, robot: int,
              t: int) -> ObserveStats:
    """One single-robot timestep: predict and update with the configured proposal, then
    resample when the effective sample size is low."""
    if p.proposal == "fastslam2":
        stats = observe_fastslam2(ps, dts, controls, obs, obs_ids, p, rng, robot, t)
    elif p.kernels and p.known:
        return _compiled_known_step(ps, dts, controls, obs, obs_ids, p, rng)
    else:
        ps.poses = predict(ps.poses, dts, controls, p, rng)
        stats = observe(ps, obs, obs_ids, p, robot, t)
    resample_if_needed(ps, p, rng)
    return stats


def _compiled_known_step(ps: ParticleSet, dts: np.ndarray, controls: np.ndarray,
                         obs: np.ndarray, obs_ids: np.ndarray, p: FilterParams,
                         rng: np.random.Generator) -> ObserveStats:
    """FastSLAM 1.0 with known association through the compiled kernels, resampling
    included: the same model, noise draws and result as ``predict``, ``observe`` and
    ``resample_if_needed``."""
    if dts.shape[0]:
        noise = rng.standard_normal((ps.n, dts.shape[0], 2), dtype=np.float32)  # as predict
        kernels.slam().predict(ps.poses, dts, controls, noise, p.sigma_v, p.sigma_turn,
                               p.wheelbase, p.motion_model == "bicycle")
    ids = obs_ids.astype(np.int64)
    missing, updated, created, ess = kernels.slam().update_known(
        ps.poses, ps.means, ps.covs, ps.labels, ps.counts, ps.log_w, ps.capacity, obs, ids,
        p.R[0, 0], p.R[0, 1], p.R[1, 1])
    if updated + created < missing.size:  # particles out of free slots: grow the set
        new_n, new_z = np.nonzero(missing)
        means, covs = init_landmarks(ps.poses[new_n], obs[new_z], p.R)
        ps.insert(new_n, means, covs, ids[new_z], 1)
        created += new_n.size
    if ess < p.resample_ess * ps.n:
        ps.select(_draw(np.exp(ps.log_w), p, rng))
    return ObserveStats(updated, created, 0)
