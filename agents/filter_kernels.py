"""The FastSLAM 1.0 kernels (numba): with known association the motion sampling and the
per-particle EKF updates, with unknown association the gating of every observation
against every candidate landmark. Plain loops, which numpy cannot run fast at a few
dozen landmarks per particle; the numpy functions of ``agents.fastslam`` are the
reference that tests compare these with. Import through ``agents.kernels.slam``:
this module imports numba. Everything is at module level, so numba's cache holds it
(functions made inside a function would be compiled again in every process), and in
this file: numba's cache does not see a change to a function of another file that a
cached kernel calls, so the kernels would go stale (the 2 x 2 inverse is written out
where it is needed for that reason).
"""

from __future__ import annotations

import math

import numpy as np

from protocol.jit import njit


@njit(cache=True)
def _wrap(a: float) -> float:
    """To [-pi, pi); a loop, as angles here are at most a few turns off."""
    while a >= math.pi:
        a -= 2.0 * math.pi
    while a < -math.pi:
        a += 2.0 * math.pi
    return a

@njit(cache=True)
def _wrap_mod(a: float) -> float:
    """To [-pi, pi) as ``se2.wrap_angle`` computes it (a floored modulo)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi

@njit(cache=True, fastmath=True, inline="always")
def _series(terms: tuple[float, ...], x2: float) -> float:
    """sum_k terms[k] x2^k, by Horner's rule (the series of ``_atan2`` and ``_sin_cos``)."""
    total = terms[len(terms) - 1]
    for k in range(len(terms) - 2, -1, -1):
        total = terms[k] + x2 * total
    return total

# atan(t) = t sum_k (-t^2)^k / (2k + 1): for |t| <= tan(pi/16) the terms past k = 11 are
# below 1e-19 of t, so twelve give atan to rounding.
_ATAN_TERMS = tuple((-1.0) ** k / (2 * k + 1) for k in range(12))
_TAN_PI_16, _TAN_3PI_16 = math.tan(math.pi / 16), math.tan(3 * math.pi / 16)
_TAN_PI_8 = math.tan(math.pi / 8)
_ATAN_TAN_PI_8 = math.atan(_TAN_PI_8)  # pi / 8 as the rounded tangent has it

@njit(cache=True, fastmath=True, inline="always")
def _atan2(y: float, x: float) -> float:
    """atan2 in [-pi, pi] to a few ulp, in arithmetic and selects alone, so that a loop
    calling it vectorises (the C library's is a call per element): the angle of the
    ratio of the smaller to the larger of |x| and |y| in [0, pi/4], moved by 0, pi/8 or
    pi/4 to within pi/16 of zero, where the series converges fast; then unfolded into
    the octant of (x, y). atan2(0, 0) is 0."""
    ax, ay = abs(x), abs(y)
    big, small = max(ax, ay), min(ax, ay)
    t = small / max(big, 1e-300)
    near_pi_4 = t > _TAN_3PI_16  # the angle is nearer pi/4 than pi/8
    near_pi_8 = (t > _TAN_PI_16) & ~near_pi_4
    centre = 1.0 if near_pi_4 else (_TAN_PI_8 if near_pi_8 else 0.0)
    offset = math.pi / 4 if near_pi_4 else (_ATAN_TAN_PI_8 if near_pi_8 else 0.0)
    u = (t - centre) / (1.0 + t * centre)
    a = offset + u * _series(_ATAN_TERMS, u * u)
    a = math.pi / 2 - a if ay > ax else a
    a = math.pi - a if x < 0.0 else a
    return -a if y < 0.0 else a

# sin and cos of r in [-pi/4, pi/4] by their series: the terms past r^17 and r^18 are
# below 1e-19, so these give both to rounding.
_SIN_TERMS = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(9))
_COS_TERMS = tuple((-1.0) ** k / math.factorial(2 * k) for k in range(10))
# pi/2 in two parts, the first with 24 bits, so that k times it is exact for any k here.
_HALF_PI_HI = float(np.float32(math.pi / 2))
_HALF_PI_LO = math.pi / 2 - _HALF_PI_HI

@njit(cache=True, fastmath=True, inline="always")
def _sin_cos(a: float) -> tuple[float, float]:
    """sin a and cos a in arithmetic and selects alone, so that a loop calling it
    vectorises: a less the nearest multiple k of pi/2, the series there, and the
    quadrant k mod 4. Within 5e-16 of the C library's for |a| below 10 (headings here
    are within a turn or so); the error grows with |a| (4e-14 at 1000)."""
    k = math.floor(a * (2.0 / math.pi) + 0.5)
    r = (a - k * _HALF_PI_HI) - k * _HALF_PI_LO
    r2 = r * r
    sin_r, cos_r = r * _series(_SIN_TERMS, r2), _series(_COS_TERMS, r2)
    quadrant = k - 4.0 * math.floor(k * 0.25)  # 0, 1, 2 or 3
    sin_a = cos_r if quadrant == 1.0 else (-sin_r if quadrant == 2.0 else
                                           (-cos_r if quadrant == 3.0 else sin_r))
    cos_a = -sin_r if quadrant == 1.0 else (-cos_r if quadrant == 2.0 else
                                            (sin_r if quadrant == 3.0 else cos_r))
    return sin_a, cos_a

@njit(cache=True, fastmath=True, inline="always")
def _wrap_once(a: float) -> float:
    """To [-pi, pi) by a whole number of turns, without a loop or a call, for a
    vectorised loop (``_wrap_mod``'s floored modulo calls ``fmod``, and ``_wrap`` loops;
    the three round alike to within an ulp or two)."""
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))

@njit(cache=True, inline="always")
def _innovation(dx: float, dy: float, sxx: float, sxy: float, syy: float, r00: float,
                r01: float, r11: float) -> tuple[float, ...]:
    """For a landmark at (dx, dy) from the robot with covariance (sxx, sxy; sxy, syy):
    the predicted range r, the Jacobian H = (a, b; c, d) of range and bearing with
    respect to the landmark, det S and S^-1 = (i00, i01; i01, i11) of the innovation
    covariance S = H Sigma H^T + R, as ``fastslam.observation_model`` computes them."""
    q = max(dx * dx + dy * dy, 1e-9)  # guard a landmark on top of the robot
    r = math.sqrt(q)
    a, b, c, d = dx / r, dy / r, -dy / q, dx / q
    u0, u1 = a * sxx + b * sxy, a * sxy + b * syy
    w0, w1 = c * sxx + d * sxy, c * sxy + d * syy
    s00 = u0 * a + u1 * b + r00
    s01 = u0 * c + u1 * d + r01
    s11 = w0 * c + w1 * d + r11
    det = s00 * s11 - s01 * s01
    return r, a, b, c, d, det, s11 / det, -s01 / det, s00 / det

@njit(cache=True, fastmath=True)
def predict(poses: np.ndarray, dts: np.ndarray, controls: np.ndarray,
                   noise: np.ndarray, sigma_v: float, sigma_turn: float,
                   wheelbase: float, bicycle: bool) -> None:
    """In place: each particle through every control step with its noise draw
    (the same model as ``fastslam.integrate``). A control step moves all particles in
    one loop, which LLVM vectorises (the sines and cosines are ``_sin_cos``'s).

    poses : (N, 3);  dts : (S,);  controls : (S, 2);  noise : (N, S, 2) standard normal
    """
    n = poses.shape[0]
    x, y, th = poses[:, 0].copy(), poses[:, 1].copy(), poses[:, 2].copy()
    v, g = np.empty(n), np.empty(n)
    for s in range(dts.shape[0]):
        dt = dts[s]
        for i in range(n):  # gathered: the noise of a step is strided
            v[i] = controls[s, 0] + sigma_v * noise[i, s, 0]
            g[i] = controls[s, 1] + sigma_turn * noise[i, s, 1]
        for i in range(n):
            step = v[i] * dt
            if bicycle:
                sin_c, cos_c = _sin_cos(th[i] + g[i])
                sin_g, _ = _sin_cos(g[i])
                x[i] += step * cos_c
                y[i] += step * sin_c
                th[i] += step * sin_g / wheelbase
            else:
                sin_c, cos_c = _sin_cos(th[i])
                x[i] += step * cos_c
                y[i] += step * sin_c
                th[i] += g[i] * dt
    for i in range(n):
        poses[i, 0], poses[i, 1], poses[i, 2] = x[i], y[i], _wrap(th[i])

@njit(cache=True)
def _slots_known(poses: np.ndarray, means: np.ndarray, covs: np.ndarray,
                 labels: np.ndarray, counts: np.ndarray, width: int, obs: np.ndarray,
                 ids: np.ndarray, r00: float, r01: float, r11: float, missing: np.ndarray
                 ) -> tuple[np.ndarray, int]:
    """The first half of ``update_known``: the slot of each observation's landmark in
    each particle, (Z, N), -1 where there is none; a landmark a particle lacks is made
    in its next free slot (slot -1 then: a new landmark is not updated), or, out of
    free slots, marked in ``missing``. Returns the slots and the landmarks made."""
    n, z_count = poses.shape[0], obs.shape[0]
    slots = np.full((z_count, n), -1, dtype=np.int64)
    created = 0
    # Particles that share an ancestor keep a landmark in the same slot: try the
    # slot the previous particle used before searching.
    guess = np.zeros(z_count, dtype=np.int64)
    # A new landmark's label is written after the particle's last observation: an id
    # observed twice in a timestep makes two landmarks, as the numpy reference does.
    new_slots, new_ids = np.empty(z_count, dtype=np.int64), np.empty(z_count, dtype=np.int64)
    for i in range(n):
        px, py, pth = poses[i, 0], poses[i, 1], poses[i, 2]
        free, new = -1, 0  # the next free slot, found at the first new landmark
        for j in range(z_count):
            slot = guess[j]
            if slot >= width or labels[i, slot] != ids[j]:
                slot = -1
                for c in range(width):
                    if labels[i, c] == ids[j]:
                        slot = c
                        break
            if slot >= 0:
                guess[j] = slots[j, i] = slot
                continue
            if free < 0:
                free = 0
                while free < width and labels[i, free] >= 0:  # slots are a prefix
                    free += 1
            if free >= width:
                missing[i, j] = True
                continue
            dist, th = obs[j, 0], pth + obs[j, 1]
            co, si = math.cos(th), math.sin(th)
            means[i, free, 0], means[i, free, 1] = px + dist * co, py + dist * si
            # G R G^T, G = (cos, -r sin; sin, r cos) the Jacobian wrt (r, b)
            g01, g11 = -dist * si, dist * co
            e00, e01 = co * r00 + g01 * r01, co * r01 + g01 * r11
            e10, e11 = si * r00 + g11 * r01, si * r01 + g11 * r11
            covs[i, free, 0, 0] = e00 * co + e01 * g01
            covs[i, free, 0, 1] = covs[i, free, 1, 0] = e00 * si + e01 * g11
            covs[i, free, 1, 1] = e10 * si + e11 * g11
            counts[i, free] = 1
            new_slots[new], new_ids[new] = free, ids[j]
            guess[j] = free
            free += 1
            new += 1
        for k in range(new):
            labels[i, new_slots[k]] = new_ids[k]
        created += new
    return slots, created

@njit(cache=True, fastmath=True, inline="always")
def _ekf_known(dx: np.ndarray, dy: np.ndarray, heading: np.ndarray, sxx: np.ndarray,
               sxy: np.ndarray, syy: np.ndarray, z_r: float, z_b: float, r00: float,
               r01: float, r11: float, step_x: np.ndarray, step_y: np.ndarray,
               new_xx: np.ndarray, new_xy: np.ndarray, new_yy: np.ndarray,
               maha: np.ndarray, det_s: np.ndarray) -> None:
    """The EKF update of one observation (range ``z_r``, bearing ``z_b``) of a landmark
    at (dx, dy) from each particle (of heading ``heading``) with covariance (sxx, sxy;
    sxy, syy): the step of its mean, its new covariance (Joseph form), the Mahalanobis
    term of the likelihood and det S. Every array (N,); inlined into ``update_known``,
    where LLVM knows its arrays apart and vectorises the loop."""
    for i in range(dx.shape[0]):
        s_xx, s_xy, s_yy = sxx[i], sxy[i], syy[i]
        r, a, b, c, d, det, i00, i01, i11 = _innovation(dx[i], dy[i], s_xx, s_xy, s_yy,
                                                        r00, r01, r11)
        u0, u1 = a * s_xx + b * s_xy, a * s_xy + b * s_yy  # H Sigma
        w0, w1 = c * s_xx + d * s_xy, c * s_xy + d * s_yy
        nu_r, nu = z_r - r, _wrap_once(z_b - _atan2(dy[i], dx[i]) + heading[i])
        # K = Sigma H^T S^-1; Sigma H^T = (H Sigma)^T
        k00 = u0 * i00 + w0 * i01
        k01 = u0 * i01 + w0 * i11
        k10 = u1 * i00 + w1 * i01
        k11 = u1 * i01 + w1 * i11
        step_x[i] = k00 * nu_r + k01 * nu
        step_y[i] = k10 * nu_r + k11 * nu
        # Joseph form: (I - K H) Sigma (I - K H)^T + K R K^T
        a00 = 1.0 - (k00 * a + k01 * c)
        a01 = -(k00 * b + k01 * d)
        a10 = -(k10 * a + k11 * c)
        a11 = 1.0 - (k10 * b + k11 * d)
        t00, t01 = a00 * s_xx + a01 * s_xy, a00 * s_xy + a01 * s_yy
        t10, t11 = a10 * s_xx + a11 * s_xy, a10 * s_xy + a11 * s_yy
        new_xx[i] = t00 * a00 + t01 * a01 + k00 * (k00 * r00 + k01 * r01) \
            + k01 * (k00 * r01 + k01 * r11)
        new_xy[i] = t00 * a10 + t01 * a11 + k00 * (k10 * r00 + k11 * r01) \
            + k01 * (k10 * r01 + k11 * r11)
        new_yy[i] = t10 * a10 + t11 * a11 + k10 * (k10 * r00 + k11 * r01) \
            + k11 * (k10 * r01 + k11 * r11)
        maha[i] = i00 * nu_r * nu_r + 2.0 * i01 * nu_r * nu + i11 * nu * nu
        det_s[i] = det

@njit(cache=True, fastmath=True)
def update_known(poses: np.ndarray, means: np.ndarray, covs: np.ndarray,
                        labels: np.ndarray, counts: np.ndarray, log_w: np.ndarray,
                        width: int, obs: np.ndarray, ids: np.ndarray,
                        r00: float, r01: float, r11: float
                        ) -> tuple[np.ndarray, int, int, float]:
    """In place: per particle and observation, the EKF update (Joseph form) of the
    landmark labelled with the observation's id and the log-likelihood (14) added
    to the weight, or, where the particle has no such landmark, a new one in its next
    free slot (as ``fastslam.init_landmarks`` and ``ParticleSet.insert`` make it, count
    1); then the weights are normalised. Returns which (particle, observation) found
    neither the landmark nor a free slot (the caller grows the set and inserts them),
    the numbers of landmarks updated and created, and the effective sample size.

    poses : (N, 3);  means : (N, C, 2);  covs : (N, C, 2, 2);  labels, counts : (N, C)
    log_w : (N,);  obs : (Z, 2);  ids : (Z,)  ->  bool (N, Z), int, int, float
    """
    n, z_count = poses.shape[0], obs.shape[0]
    missing = np.zeros((n, z_count), dtype=np.bool_)
    slots, created = _slots_known(poses, means, covs, labels, counts, width, obs, ids,
                                  r00, r01, r11, missing)
    updated = 0
    # Each observation updates its landmark in every particle at once (particles are
    # independent, and each particle's observations still come in order): gathered into
    # arrays over the particles, the EKF's arithmetic is one loop without calls or
    # branches, which LLVM vectorises.
    dx, dy, heading = np.empty(n), np.empty(n), np.empty(n)
    sxx, sxy, syy = np.empty(n), np.empty(n), np.empty(n)
    step_x, step_y, new_xx, new_xy, new_yy = (np.empty(n), np.empty(n), np.empty(n),
                                              np.empty(n), np.empty(n))
    maha, det = np.empty(n), np.empty(n)
    quad, dets = np.zeros(n), np.ones(n)  # sums of Mahalanobis terms; products of det S
    log2pi2 = 2.0 * math.log(2.0 * math.pi)
    for j in range(z_count):
        z_r, z_b = obs[j, 0], obs[j, 1]
        for i in range(n):
            slot = slots[j, i]
            if slot < 0:  # a harmless stand-in, not written back
                dx[i], dy[i], heading[i] = 1.0, 0.0, 0.0
                sxx[i], sxy[i], syy[i] = 1.0, 0.0, 1.0
                continue
            dx[i] = means[i, slot, 0] - poses[i, 0]
            dy[i] = means[i, slot, 1] - poses[i, 1]
            heading[i] = poses[i, 2]
            sxx[i], sxy[i], syy[i] = covs[i, slot, 0, 0], covs[i, slot, 0, 1], covs[i, slot, 1, 1]
        _ekf_known(dx, dy, heading, sxx, sxy, syy, z_r, z_b, r00, r01, r11, step_x, step_y,
                   new_xx, new_xy, new_yy, maha, det)
        for i in range(n):
            slot = slots[j, i]
            if slot < 0:
                continue
            updated += 1
            means[i, slot, 0] += step_x[i]
            means[i, slot, 1] += step_y[i]
            covs[i, slot, 0, 0], covs[i, slot, 1, 1] = new_xx[i], new_yy[i]
            covs[i, slot, 0, 1] = covs[i, slot, 1, 0] = new_xy[i]
            quad[i] += maha[i]
            dets[i] *= det[i]
            if dets[i] < 1e-200 or dets[i] > 1e200:  # keep the product in range
                log_w[i] -= 0.5 * math.log(dets[i])
                dets[i] = 1.0
            log_w[i] -= 0.5 * log2pi2
    for i in range(n):
        log_w[i] -= 0.5 * (quad[i] + math.log(dets[i]))
    top = log_w.max()
    total = 0.0
    for i in range(n):
        total += math.exp(log_w[i] - top)
    shift = top + math.log(total)
    sq = 0.0
    for i in range(n):
        log_w[i] -= shift
        w = math.exp(log_w[i])
        sq += w * w
    return missing, updated, created, 1.0 / sq

@njit(cache=True)
def resample(weights: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Indices drawn with pointer i at (u_i + i) / N (one u for all: systematic), as
    ``resampling.resample`` draws them: the same sums in the same order, so the same
    indices.

    weights : (N,) summing to 1;  u : (1,) or (N,)  ->  int64 (N,)
    """
    n = weights.shape[0]
    idx = np.empty(n, dtype=np.int64)
    j, cdf = 0, weights[0]
    for i in range(n):
        pointer = (u[0 if u.shape[0] == 1 else i] + i) / n
        while j < n - 1 and cdf <= pointer:  # pointers ascend: one walk up the sums
            j += 1
            cdf += weights[j]
        idx[i] = j
    return idx

@njit(cache=True)
def candidates(poses: np.ndarray, means: np.ndarray, labels: np.ndarray, width: int,
               reach2: float) -> tuple[np.ndarray, np.ndarray]:
    """The candidate slots of ``fastslam.associate_unknown``: the columns (below
    ``width``) where some particle holds a landmark within sqrt(``reach2``) of its pose,
    and per particle which of them it holds so.

    poses : (N, 3);  means : (N, C, 2);  labels : (N, C)  ->  cols (W,), valid (N, W)
    """
    n = poses.shape[0]
    near = np.zeros((n, width), dtype=np.bool_)
    hit = np.zeros(width, dtype=np.bool_)
    for i in range(n):
        px, py = poses[i, 0], poses[i, 1]
        for c in range(width):
            if labels[i, c] >= 0:
                dx, dy = means[i, c, 0] - px, means[i, c, 1] - py
                if dx * dx + dy * dy < reach2:
                    near[i, c] = True
                    hit[c] = True
    cols = np.nonzero(hit)[0]
    valid = np.empty((n, cols.shape[0]), dtype=np.bool_)
    for i in range(n):
        for k in range(cols.shape[0]):
            valid[i, k] = near[i, cols[k]]
    return cols, valid

@njit(cache=True)
def gate_unknown(poses: np.ndarray, means: np.ndarray, covs: np.ndarray,
                 cols: np.ndarray, valid: np.ndarray, obs: np.ndarray,
                 r00: float, r01: float, r11: float, gate_known: float,
                 gate_new: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The gating and assignment of ``fastslam.associate_unknown`` (FastSLAM 1.0): per
    particle, observations take candidates below ``gate_known`` one to one by score
    (d2 + log|S|), the best pair first, ties to the lower observation and then the
    lower candidate, as ``fastslam.assign_one_to_one``; with which observations had a
    candidate below ``gate_known``, the smallest Mahalanobis distance, and which
    candidates lie within ``gate_new`` of some observation that no landmark took.

    poses : (N, 3);  means : (N, C, 2);  covs : (N, C, 2, 2);  cols : (W,) slots;
    valid : (N, W);  obs : (Z, 2)  ->  slot (N, Z) (-1: none), gated (N, Z),
    min d2 (N, Z) (exact up to the larger gate, beyond it only known to exceed it),
    near (N, W)
    """
    n, w_count, z_count = poses.shape[0], cols.shape[0], obs.shape[0]
    slot = np.full((n, z_count), -1, dtype=np.int64)
    gated = np.zeros((n, z_count), dtype=np.bool_)
    min_d2 = np.full((n, z_count), np.inf)
    near = np.zeros((n, w_count), dtype=np.bool_)
    # A pair whose range innovation alone puts d2 beyond both gates is skipped: d2 is
    # at least the smallest eigenvalue of S^-1 times nu_r^2 (the margin covers rounding).
    beyond = max(gate_known, gate_new) * (1.0 + 1e-9) + 1e-12
    # Per candidate: predicted range and bearing, S^-1, log|S| and S^-1's smallest
    # eigenvalue.
    pred = np.empty((w_count, 7))
    # The gated pairs of one particle, in (observation, candidate) order.
    pair_score = np.empty(w_count * z_count)
    pair_z = np.empty(w_count * z_count, dtype=np.int64)
    pair_k = np.empty(w_count * z_count, dtype=np.int64)
    taken = np.zeros(w_count, dtype=np.bool_)
    close_z = np.empty(w_count * z_count, dtype=np.int64)
    close_k = np.empty(w_count * z_count, dtype=np.int64)
    for i in range(n):
        px, py, pth = poses[i, 0], poses[i, 1], poses[i, 2]
        for k in range(w_count):
            if not valid[i, k]:
                continue
            c = cols[k]
            dx, dy = means[i, c, 0] - px, means[i, c, 1] - py
            r, _, _, _, _, det, i00, i01, i11 = _innovation(
                dx, dy, covs[i, c, 0, 0], covs[i, c, 0, 1], covs[i, c, 1, 1], r00, r01, r11)
            pred[k, 0], pred[k, 1] = r, _wrap_mod(math.atan2(dy, dx) - pth)
            pred[k, 2], pred[k, 3], pred[k, 4] = i00, i01, i11
            pred[k, 5] = math.log(det)
            half = 0.5 * (pred[k, 2] - pred[k, 4])
            top = 0.5 * (pred[k, 2] + pred[k, 4]) + math.sqrt(half * half
                                                              + pred[k, 3] * pred[k, 3])
            pred[k, 6] = 1.0 / (det * top)  # det(S^-1) / its largest: no cancellation
        m = 0
        c_count = 0
        for j in range(z_count):
            for k in range(w_count):
                if not valid[i, k]:
                    continue
                nu_r = obs[j, 0] - pred[k, 0]
                if pred[k, 6] * nu_r * nu_r > beyond:
                    continue
                nu_b = _wrap_mod(obs[j, 1] - pred[k, 1])
                d2 = (pred[k, 2] * nu_r * nu_r + 2.0 * pred[k, 3] * nu_r * nu_b
                      + pred[k, 4] * nu_b * nu_b)
                if d2 < min_d2[i, j]:
                    min_d2[i, j] = d2
                if d2 < gate_new:
                    close_z[c_count], close_k[c_count] = j, k
                    c_count += 1
                if d2 < gate_known:
                    gated[i, j] = True
                    pair_score[m], pair_z[m], pair_k[m] = d2 + pred[k, 5], j, k
                    m += 1
        taken[:] = False
        for e in np.argsort(pair_score[:m], kind="mergesort"):  # stable: ties in order
            j, k = pair_z[e], pair_k[e]
            if slot[i, j] < 0 and not taken[k]:
                slot[i, j] = cols[k]
                taken[k] = True
        for e in range(c_count):
            if slot[i, close_z[e]] < 0:
                near[i, close_k[e]] = True
    return slot, gated, min_d2, near

@njit(cache=True)
def update_unknown(poses: np.ndarray, means: np.ndarray, covs: np.ndarray,
                   labels: np.ndarray, counts: np.ndarray, log_w: np.ndarray,
                   slot: np.ndarray, cols: np.ndarray, near: np.ndarray, obs: np.ndarray,
                   r00: float, r01: float, r10: float, r11: float, weigh: bool,
                   log_p0: float, sighting_weight: int, count_max: int,
                   view_range2: float, half_fov: float) -> tuple[np.ndarray, int]:
    """In place, the map update of ``fastslam.update_map`` after unknown association,
    the same arithmetic in the same order: per particle and observation with a slot,
    the EKF update (Joseph form) of that slot; if ``weigh``, the log-likelihoods (24)
    and ``log_p0`` per observation without a slot added to the weight (not
    normalised); then the existence counts of the candidate slots ``cols``. Returns
    which candidates' counts fell below zero (to be deleted) and the number of
    updates.

    poses : (N, 3);  means : (N, C, 2);  covs : (N, C, 2, 2);  labels, counts : (N, C)
    log_w : (N,);  slot : (N, Z);  cols : (W,);  near : (N, W);  obs : (Z, 2)
    ->  bool (N, W), int
    """
    n, z_count, w_count = poses.shape[0], obs.shape[0], cols.shape[0]
    log2pi2 = (2.0 * np.pi) ** 2
    dead = np.zeros((n, w_count), dtype=np.bool_)
    seen = np.zeros(means.shape[1], dtype=np.bool_)
    updates = 0
    for i in range(n):
        px, py, pth = poses[i, 0], poses[i, 1], poses[i, 2]
        gain, missing = 0.0, z_count
        for j in range(z_count):
            s = slot[i, j]
            if s < 0:
                continue
            missing -= 1
            updates += 1
            seen[s] = True
            dx, dy = means[i, s, 0] - px, means[i, s, 1] - py
            c00, c01, c10, c11 = covs[i, s, 0, 0], covs[i, s, 0, 1], covs[i, s, 1, 0], \
                covs[i, s, 1, 1]
            r, a, b, c, d, det, i00, i01, i11 = _innovation(
                dx, dy, c00, c01, c11, r00, r01, r11)
            p0, p1 = c00 * a + c01 * b, c00 * c + c01 * d  # Sigma H^T
            p2, p3 = c10 * a + c11 * b, c10 * c + c11 * d
            g0, g1 = p0 * i00 + p1 * i01, p0 * i01 + p1 * i11  # K = Sigma H^T S^-1
            g2, g3 = p2 * i00 + p3 * i01, p2 * i01 + p3 * i11
            nu_r = obs[j, 0] - r
            nu_b = _wrap_mod(obs[j, 1] - _wrap_mod(math.atan2(dy, dx) - pth))
            means[i, s, 0] = means[i, s, 0] + g0 * nu_r + g1 * nu_b
            means[i, s, 1] = means[i, s, 1] + g2 * nu_r + g3 * nu_b
            a0, a1 = 1.0 - (g0 * a + g1 * c), -(g0 * b + g1 * d)  # I - K H
            a2, a3 = -(g2 * a + g3 * c), 1.0 - (g2 * b + g3 * d)
            t0, t1 = a0 * c00 + a1 * c10, a0 * c01 + a1 * c11  # (I - K H) Sigma
            t2, t3 = a2 * c00 + a3 * c10, a2 * c01 + a3 * c11
            k0, k1 = g0 * r00 + g1 * r10, g0 * r01 + g1 * r11  # K R
            k2, k3 = g2 * r00 + g3 * r10, g2 * r01 + g3 * r11
            off = 0.5 * ((t0 * a2 + t1 * a3) + (t2 * a0 + t3 * a1)
                         + (k0 * g2 + k1 * g3) + (k2 * g0 + k3 * g1))
            covs[i, s, 0, 0] = (t0 * a0 + t1 * a1) + (k0 * g0 + k1 * g1)
            covs[i, s, 0, 1] = covs[i, s, 1, 0] = off
            covs[i, s, 1, 1] = (t2 * a2 + t3 * a3) + (k2 * g2 + k3 * g3)
            d2 = i00 * nu_r * nu_r + 2.0 * i01 * nu_r * nu_b + i11 * nu_b * nu_b
            gain += -0.5 * d2 - 0.5 * math.log(log2pi2 * det)
        if weigh:
            log_w[i] = log_w[i] + gain + log_p0 * missing
        for k in range(w_count):
            s = cols[k]
            count = np.int32(counts[i, s])
            if seen[s]:
                count += sighting_weight
            elif labels[i, s] >= 0 and not near[i, k]:  # missed if in view
                dx, dy = means[i, s, 0] - px, means[i, s, 1] - py
                if (dx * dx + dy * dy < view_range2
                        and abs(_wrap_mod(math.atan2(dy, dx) - pth)) < half_fov):
                    count -= 1
            counts[i, s] = min(count, count_max)
            dead[i, k] = count < 0
        for j in range(z_count):
            if slot[i, j] >= 0:
                seen[slot[i, j]] = False
    return dead, updates
