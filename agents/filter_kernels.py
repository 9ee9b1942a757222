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

@njit(cache=True, inline="always")
def _innovation(dx: float, dy: float, sxx: float, sxy: float, syy: float, r00: float,
                r01: float, r11: float) -> tuple[float, ...]:
    """For a landmark at (dx, dy) from the robot with covariance (sxx, sxy; sxy, syy):
    the predicted range r, the Jacobian H = (a, b; c, d) of range and bearing with
    respect to the landmark, det S and S^-1 = (i00, i01; i01, i11) of the innovation
    covariance S = H Sigma H^T + R, as ``fastslam.observation_model`` computes them.
    (``update_known`` keeps its own copy: inlined under its fastmath, this rounds
    differently.)"""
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
    (the same model as ``fastslam.integrate``).

    poses : (N, 3);  dts : (S,);  controls : (S, 2);  noise : (N, S, 2) standard normal
    """
    for i in range(poses.shape[0]):
        x, y, th = poses[i, 0], poses[i, 1], poses[i, 2]
        for s in range(dts.shape[0]):
            v = controls[s, 0] + sigma_v * noise[i, s, 0]
            g = controls[s, 1] + sigma_turn * noise[i, s, 1]
            step = v * dts[s]
            if bicycle:
                x += step * math.cos(th + g)
                y += step * math.sin(th + g)
                th += step * math.sin(g) / wheelbase
            else:
                x += step * math.cos(th)
                y += step * math.sin(th)
                th += g * dts[s]
        poses[i, 0], poses[i, 1], poses[i, 2] = x, y, _wrap(th)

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
    updated = created = 0
    log2pi2 = 2.0 * math.log(2.0 * math.pi)
    # Particles that share an ancestor keep a landmark in the same slot: try the
    # slot the previous particle used before searching.
    guess = np.zeros(z_count, dtype=np.int64)
    # A new landmark's label is written after the particle's last observation: an id
    # observed twice in a timestep makes two landmarks, as the numpy reference does.
    new_slots, new_ids = np.empty(z_count, dtype=np.int64), np.empty(z_count, dtype=np.int64)
    for i in range(n):
        px, py, pth = poses[i, 0], poses[i, 1], poses[i, 2]
        quad, dets = 0.0, 1.0  # sum of Mahalanobis terms; product of det S (one log)
        free, new = -1, 0  # the next free slot, found at the first new landmark
        for j in range(z_count):
            slot = guess[j]
            if slot >= width or labels[i, slot] != ids[j]:
                slot = -1
                for c in range(width):
                    if labels[i, c] == ids[j]:
                        slot = c
                        break
            if slot < 0:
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
                continue
            guess[j] = slot
            updated += 1
            dx, dy = means[i, slot, 0] - px, means[i, slot, 1] - py
            q = max(dx * dx + dy * dy, 1e-9)
            r = math.sqrt(q)
            a, b, c_, d = dx / r, dy / r, -dy / q, dx / q  # H
            sxx, sxy, syy = covs[i, slot, 0, 0], covs[i, slot, 0, 1], covs[i, slot, 1, 1]
            u0, u1 = a * sxx + b * sxy, a * sxy + b * syy  # H Sigma
            w0, w1 = c_ * sxx + d * sxy, c_ * sxy + d * syy
            s00 = u0 * a + u1 * b + r00
            s01 = u0 * c_ + u1 * d + r01
            s11 = w0 * c_ + w1 * d + r11
            det = s00 * s11 - s01 * s01
            i00, i01, i11 = s11 / det, -s01 / det, s00 / det
            nu_r = obs[j, 0] - r
            nu_b = _wrap(obs[j, 1] - _wrap(math.atan2(dy, dx) - pth))
            # K = Sigma H^T S^-1; Sigma H^T = (H Sigma)^T
            k00 = u0 * i00 + w0 * i01
            k01 = u0 * i01 + w0 * i11
            k10 = u1 * i00 + w1 * i01
            k11 = u1 * i01 + w1 * i11
            means[i, slot, 0] += k00 * nu_r + k01 * nu_b
            means[i, slot, 1] += k10 * nu_r + k11 * nu_b
            # Joseph form: (I - K H) Sigma (I - K H)^T + K R K^T
            a00 = 1.0 - (k00 * a + k01 * c_)
            a01 = -(k00 * b + k01 * d)
            a10 = -(k10 * a + k11 * c_)
            a11 = 1.0 - (k10 * b + k11 * d)
            t00, t01 = a00 * sxx + a01 * sxy, a00 * sxy + a01 * syy
            t10, t11 = a10 * sxx + a11 * sxy, a10 * sxy + a11 * syy
            n00 = t00 * a00 + t01 * a01 + k00 * (k00 * r00 + k01 * r01) \
                + k01 * (k00 * r01 + k01 * r11)
            n01 = t00 * a10 + t01 * a11 + k00 * (k10 * r00 + k11 * r01) \
                + k01 * (k10 * r01 + k11 * r11)
            n11 = t10 * a10 + t11 * a11 + k10 * (k10 * r00 + k11 * r01) \
                + k11 * (k10 * r01 + k11 * r11)
            covs[i, slot, 0, 0], covs[i, slot, 1, 1] = n00, n11
            covs[i, slot, 0, 1] = covs[i, slot, 1, 0] = n01
            quad += i00 * nu_r * nu_r + 2.0 * i01 * nu_r * nu_b + i11 * nu_b * nu_b
            dets *= det
            if dets < 1e-200 or dets > 1e200:  # keep the product in range
                log_w[i] -= 0.5 * math.log(dets)
                dets = 1.0
            log_w[i] -= 0.5 * log2pi2
        log_w[i] -= 0.5 * (quad + math.log(dets))
        for k in range(new):
            labels[i, new_slots[k]] = new_ids[k]
        created += new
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
    candidates lie within ``gate_new`` of some observation.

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
                    near[i, k] = True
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
