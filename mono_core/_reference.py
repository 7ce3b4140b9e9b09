"""Plain-numpy references of the compiled kernels added for issue 10 (:mod:`mono_core._kernels`) and of the
least-squares spline of :mod:`mono_core.spline`: the same formulas written with array operations, for the tests that
compare the two on rendered frames (``tests/mono_core/test_kernels_reference.py``) and on ridge offsets
(``tests/mono_core/test_spline.py``). Not used on the per-frame path.
"""

from __future__ import annotations

import math

import numpy as np

from ._kernels import MISS_SPREAD
from .profile import Centreline, sample_bilinear


def lattice_fit(ids, s, w, c_prior: float, iterations: int):
    """:func:`mono_core._kernels.lattice_fit`: ``(ok, a, b, c, k0, rms)`` by (weighted) least squares."""
    k = np.asarray(ids, dtype=np.float64)
    x = np.asarray(s, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    n = k.size
    if n < 2 or np.unique(k).size < 2:
        return False, 0.0, 0.0, 0.0, 0.0, float("nan")
    k0 = float(np.average(k, weights=w))
    kk = k - k0
    sw = np.sqrt(w)
    if np.unique(k).size == 2:
        c = float(c_prior)
        A = np.stack([kk, np.ones(n)], axis=1) * sw[:, None]
        sol, *_ = np.linalg.lstsq(A, x * (c * kk + 1.0) * sw, rcond=None)
        return True, float(sol[0]), float(sol[1]), c, k0, float("nan")
    A = np.stack([kk, np.ones(n), -kk * x], axis=1) * sw[:, None]
    sol, *_ = np.linalg.lstsq(A, x * sw, rcond=None)
    a, b, c = (float(v) for v in sol)
    for _ in range(iterations):
        den = c * kk + 1.0
        if np.any(den <= 0.05):
            return False, 0.0, 0.0, 0.0, 0.0, float("nan")
        pred = (a * kk + b) / den
        J = np.stack([kk / den, 1.0 / den, -pred * kk / den], axis=1)
        step, *_ = np.linalg.lstsq(J * sw[:, None], (x - pred) * sw, rcond=None)
        a, b, c = a + step[0], b + step[1], c + step[2]
    den = c * kk + 1.0
    if np.any(den <= 0.05) or not all(math.isfinite(v) for v in (a, b, c)):
        return False, 0.0, 0.0, 0.0, 0.0, float("nan")
    r = x - (a * kk + b) / den
    return True, a, b, c, k0, float(np.sqrt(np.mean(r * r)))


def lattice_residuals(ids, s):
    """:func:`mono_core._kernels.lattice_residuals`: equal-weight fit, ``(ok, residuals, 1 - leverage)``."""
    ids = np.asarray(ids, dtype=np.float64)
    n = ids.size
    ok, a, b, c, k0, _ = lattice_fit(ids, s, np.ones(n), 0.0, 2)
    if not ok or n < 3:
        return False, np.zeros(n), np.ones(n)
    kk = ids - k0
    den = c * kk + 1.0
    pred = (a * kk + b) / den
    J = np.stack([kk / den, 1.0 / den, -pred * kk / den], axis=1)
    h = np.einsum("ij,jk,ik->i", J, np.linalg.inv(J.T @ J), J)
    return True, np.asarray(s) - pred, np.clip(1.0 - h, 0.0, 1.0)


def saturated_counts(image, channel: int, line: Centreline, s_m, mlen, half_width: int, level: float):
    """:func:`mono_core._kernels.saturated_counts`: clipped pixels over each band and 3 px beyond its ends."""
    s_m = np.asarray(s_m, dtype=np.float64)
    mlen = np.where(np.isfinite(mlen), mlen, 0.0)
    k = np.linspace(-1.0, 1.0, 15)
    s = s_m[:, None, None] + (0.5 * np.asarray(mlen)[:, None, None] + 3.0) * k[None, :, None]
    t = np.arange(-half_width - 1, half_width + 2, dtype=np.float64)
    pts = line.points(np.broadcast_to(s, (s_m.size, k.size, t.size)), t[None, None, :])
    bad = ~np.isfinite(pts).all(axis=-1)
    pts = np.where(bad[..., None], -1.0, pts)  # outside: NaN samples (a failed fit's NaN position)
    v = sample_bilinear(image, channel, pts[..., 0], pts[..., 1])
    return np.sum(v >= level, axis=(1, 2)).astype(np.float64)


def markers_in_view(line: Centreline, pred, lengths, L: float, W: float, margin: float, width: int, height: int):
    """:func:`mono_core._kernels.markers_in_view` with array operations."""
    reach = np.maximum(lengths, L) + W + 10.0
    n = pred.size
    ends = line.points(np.concatenate([pred - reach, pred + reach]))
    inside = ((ends[:, 0] >= margin) & (ends[:, 0] <= width - 1 - margin) & (ends[:, 1] >= margin)
              & (ends[:, 1] <= height - 1 - margin))
    return inside[:n] & inside[n:]


def track_state(s_prev, pred, lengths_prev, depth_ref, sigma_ref, lat_resid, lat_c, ids_acc, s_acc, sig_acc,
                len_acc, depth_acc):
    """:func:`mono_core._kernels.track_state` with array operations."""
    n = s_prev.size
    w = 1.0 / sig_acc ** 2
    kk = ids_acc.astype(np.float64)
    ok, a, b, c, k0, _ = lattice_fit(kk, s_acc - lat_resid[ids_acc], w, lat_c, 2)
    s_new = pred.copy()
    if ok:
        x = np.arange(n) - k0
        s_new = (a * x + b) / (c * x + 1.0) + lat_resid
    s_new[ids_acc] = s_acc
    vel = np.zeros(n)
    vel[ids_acc] = s_acc - s_prev[ids_acc]
    lengths = lengths_prev.copy()
    lengths[ids_acc] = len_acc
    seen = np.zeros(n, dtype=bool)
    seen[ids_acc] = True
    d_ref, s_ref, resid = depth_ref.copy(), sigma_ref.copy(), lat_resid.copy()
    d_old, s_old = d_ref[ids_acc], s_ref[ids_acc]
    d_ref[ids_acc] = np.where(np.isfinite(d_old), d_old + 0.2 * (depth_acc - d_old), depth_acc)
    s_ref[ids_acc] = np.where(np.isfinite(s_old), s_old + 0.2 * (sig_acc - s_old), sig_acc)
    c_new = lat_c
    if ids_acc.size >= 3:
        ok2, a2, b2, c2, k02, _ = lattice_fit(kk, s_acc, w, 0.0, 2)
        if ok2:
            c_new = c2
            if ids_acc.size >= 4:
                x = kk - k02
                r = s_acc - (a2 * x + b2) / (c2 * x + 1.0)
                resid[ids_acc] += 0.3 * (r - resid[ids_acc])
    return s_new, vel, lengths, seen, d_ref, s_ref, resid, c_new


def gate_markers(s_m, sigma, rp, depth, mlen, sat, pred, ids, seen, depth_ref, len_ref, sigma_ref, lat_resid,
                 s_all, ncc_min, depth_min, lim_d, lim_l, lim_s, max_change, c_prior):
    """:func:`mono_core._kernels.gate_markers` with array operations: ``(code, value, value2)``."""
    m = s_m.size
    code = np.zeros(m, dtype=np.int64)
    val = np.zeros(m)
    val2 = np.zeros(m)
    with np.errstate(invalid="ignore"):
        fin = np.isfinite(s_m) & np.isfinite(depth) & np.isfinite(sigma) & (sigma > 0)
        low = fin & ~(rp >= ncc_min)
        shallow = fin & ~low & ~(depth > depth_min)
    code[~fin] = 1
    code[low], val[low] = 2, rp[low]
    code[shallow], val[shallow] = 3, depth[shallow]
    acc = code == 0
    if not acc.any():
        return code, val, val2

    def relative(v, ref):
        with np.errstate(invalid="ignore", divide="ignore"):
            q = v / ref
        ok = acc & np.isfinite(q)
        if not ok.any():
            return np.ones(m)
        return np.where(np.isfinite(q), q / float(np.median(q[ok])), 1.0)

    dq = relative(depth, depth_ref[ids])
    lq = relative(mlen, len_ref[ids])
    sq = relative(sigma, sigma_ref[ids])
    c4 = acc & ~((1.0 / lim_d <= dq) & (dq <= lim_d))
    c5 = acc & ~c4 & (np.abs(lq - 1.0) > lim_l)
    c6 = acc & ~c4 & ~c5 & (sq > lim_s)
    code[c4], val[c4] = 4, dq[c4]
    code[c5], val[c5] = 5, lq[c5]
    code[c6], val[c6] = 6, sq[c6]
    acc = code == 0
    if acc.any():
        base = float(np.median(sat[acc]))
        c7 = acc & (sat >= 3) & (sat > 2.0 * base + 2.0)
        code[c7], val[c7] = 7, sat[c7]
    acc = code == 0
    gaps = np.abs(np.diff(s_all))
    local = np.interp(ids, np.arange(gaps.size) + 0.5, gaps) if gaps.size else np.full(m, np.inf)
    disp = s_m - pred
    if acc.sum() >= 3:
        med = float(np.median(disp[acc]))
        c8 = acc & (np.abs(disp - med) > max_change * local + MISS_SPREAD * abs(med))
        code[c8], val[c8] = 8, (disp - med)[c8]
    elif acc.sum() == 2:
        j0, j1 = np.flatnonzero(acc)
        change = abs((s_m[j1] - s_m[j0]) / (pred[j1] - pred[j0]) - 1.0)
        if change > max_change:
            code[[j0, j1]], val[[j0, j1]] = 9, change
    acc = code == 0
    back = acc & ~seen[ids]
    stay = acc & seen[ids]
    if back.any() and stay.sum() >= 2:
        ok, a, b, c, k0, _ = lattice_fit(ids[stay].astype(np.float64), s_m[stay] - lat_resid[ids[stay]],
                                         1.0 / sigma[stay] ** 2, c_prior, 2)
        if ok:
            kk = ids - k0
            off = s_m - (a * kk + b) / (c * kk + 1.0) - lat_resid[ids]
            tol = 1.0 + 4.0 * sigma + 0.02 * local
            c10 = back & (np.abs(off) > tol)
            code[c10], val[c10], val2[c10] = 10, off[c10], tol[c10]
    return code, val, val2


def profile_lines(width_px: float, fixed: int, margin_px: float):
    """:func:`mono_core._kernels.profile_lines` with array operations."""
    if fixed >= 0:
        return np.arange(-fixed, fixed + 1, dtype=np.float64), np.ones(2 * fixed + 1)
    half = 0.5 * width_px
    if not np.isfinite(half) or half - margin_px <= 1.0:
        return np.zeros(1), np.ones(1)
    kmax = int(np.ceil(half - margin_px)) - 1
    t = np.arange(-kmax, kmax + 1, dtype=np.float64)
    return t, np.clip(half - np.abs(t) - margin_px, 0.0, 1.0)


def profile_weighted(image, channel: int, line: Centreline, s, t, w, invert: bool):
    """:func:`mono_core._kernels.profile_weighted`: the weighted mean over the lines at cross offsets ``t`` of
    :func:`mono_core.profile.sample_bilinear` samples (NaN where a line leaves the image)."""
    s = np.asarray(s, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    d = line.offset(s)[None, :] + t[:, None]
    u, n = line.direction, line.normal
    v = sample_bilinear(image, channel, line.origin_px[0] + s[None, :] * u[0] + d * n[0],
                        line.origin_px[1] + s[None, :] * u[1] + d * n[1])
    if invert:
        v = 255.0 - v
    w = np.asarray(w, dtype=np.float64)
    return (w[:, None] * v).sum(axis=0) / w.sum()


def excess_solve(d2, A, B, clip: float, target: float) -> float:
    """:func:`mono_core._kernels.excess_solve` with array operations."""
    def stat(e2):
        return float(np.mean(np.minimum(d2 / (A + B * e2), clip))) - target

    if stat(0.0) <= 0.0:
        return 0.0
    lo, hi = 0.0, float(np.median(d2 / B)) + 1e-12
    while stat(hi) > 0.0:
        hi *= 4.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if stat(mid) > 0.0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-4 * hi:
            break
    return math.sqrt(0.5 * (lo + hi))


def scale_solve(d2, A, clip: float, target: float, f2_min: float) -> float:
    """:func:`mono_core._kernels.scale_solve` with array operations."""
    def stat(f2):
        return float(np.mean(np.minimum(d2 / (A * f2), clip))) - target

    if stat(1.0) >= 0.0:
        return 1.0
    if stat(f2_min) <= 0.0:
        return math.sqrt(f2_min)
    lo, hi = f2_min, 1.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if stat(mid) > 0.0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-4 * hi:
            break
    return math.sqrt(0.5 * (lo + hi))
