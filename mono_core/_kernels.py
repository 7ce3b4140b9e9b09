"""Compiled (numba) inner loops of the per-frame tracking path.

Each kernel computes exactly what the array code it replaced computed (same formulas, same order of the
sums; checked on rendered frames against that code before it was removed, see the commit history), one
column or one marker at a time instead of through dozens of small numpy calls: at ~2 us per numpy call the
call overhead, not the arithmetic, was the cost of a tracking frame.

The public functions that use them (:func:`mono_core.profile.sample_strip`,
:func:`mono_core.line.ridge_centres`, :func:`mono_core.markers.ncc_at`, :func:`mono_core.markers.subpixel_fit`)
keep their documented contracts; see their docstrings for the meaning of the arguments. Compiled code is
cached next to this file (``__pycache__``), so only the first run on a machine pays the compilation.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_SQRT2 = math.sqrt(2.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)


@njit(cache=True, nogil=True)
def strip_samples(img, channel, ox, oy, ux, uy, q0, q1, q2, s, t, invert):  # pragma: no cover - compiled
    """Bilinear samples of ``img`` (H, W, C) uint8 on the grid ``t`` (K,) x ``s`` (M,) around a centreline:
    ``(K, M)`` float64, NaN outside ``[0, W-1] x [0, H-1]`` (coordinates clipped to ``W - 1.000001`` on the
    last column/row, like :func:`mono_core.profile.sample_bilinear`)."""
    h, w = img.shape[0], img.shape[1]
    K, M = t.size, s.size
    out = np.empty((K, M))
    nx, ny = -uy, ux
    xmax, ymax = w - 1.000001, h - 1.000001
    for j in range(M):
        sj = s[j]
        off = q0 + sj * (q1 + sj * q2)
        bx = ox + sj * ux
        by = oy + sj * uy
        for k in range(K):
            d = off + t[k]
            x = bx + d * nx
            y = by + d * ny
            if not (x >= 0.0 and y >= 0.0 and x <= w - 1 and y <= h - 1):
                out[k, j] = np.nan
                continue
            x = min(x, xmax)
            y = min(y, ymax)
            x0 = int(x)
            y0 = int(y)
            fx = x - x0
            fy = y - y0
            v00 = float(img[y0, x0, channel])
            v10 = float(img[y0 + 1, x0, channel])
            top = v00 + fx * (float(img[y0, x0 + 1, channel]) - v00)
            bot = v10 + fx * (float(img[y0 + 1, x0 + 1, channel]) - v10)
            v = top + fy * (bot - top)
            out[k, j] = 255.0 - v if invert else v
    return out


@njit(cache=True, nogil=True)
def ridge_centres(strip, t0, half_window, start, use_start, plateau, iterations):  # pragma: no cover
    """Kernel of :func:`mono_core.line.ridge_centres`: ``(centre (M,), height (M,))``, NaN where not found."""
    K, M = strip.shape
    hw = int(math.ceil(half_window + 1.0))
    lo_ok = hw + plateau
    centre = np.full(M, np.nan)
    height = np.full(M, np.nan)
    for j in range(M):
        finite = True
        kmax, vbest = 0, -np.inf
        for k in range(K):
            v = strip[k, j]
            if not math.isfinite(v):
                finite = False
            elif v > vbest:
                vbest, kmax = v, k
        if not finite:
            continue
        c = (start[j] - t0) if use_start else float(kmax)
        bad = False
        hj = np.nan
        for _ in range(iterations):
            if not math.isfinite(c):
                bad = True
                break
            ci = int(np.rint(c))
            if ci - hw - plateau < 0 or ci + hw + plateau >= K:
                bad = True
                break
            bl = 0.0
            br = 0.0
            for p in range(plateau):
                bl += strip[ci - hw - 1 - p, j]
                br += strip[ci + hw + 1 + p, j]
            bl /= plateau
            br /= plateau
            xl = ci - hw - 1 - (plateau - 1) / 2.0
            xr = ci + hw + 1 + (plateau - 1) / 2.0
            slope = (br - bl) / (xr - xl)
            sw = 0.0
            swx = 0.0
            vmax = -np.inf
            for o in range(-hw, hw + 1):
                idx = ci + o
                v = strip[idx, j] - (bl + slope * (idx - xl))
                a = min(max(half_window + 0.5 - abs(idx - c), 0.0), 1.0)
                av = a * max(v, 0.0)
                sw += av
                swx += av * idx
                if v > vmax:
                    vmax = v
            hj = vmax
            if not sw > 0.0:
                bad = True
                break
            cn = swx / sw
            if not math.isfinite(cn):
                bad = True
                break
            c = cn
        if not bad:
            centre[j] = t0 + c
            height[j] = hj
    return centre, height


@njit(cache=True, nogil=True)
def ncc_rows(p, tmpl, k):  # pragma: no cover - compiled
    """Kernel of :func:`mono_core.markers.ncc_at` with one template per row: ``tmpl`` (n, T), ``k`` (n, K)."""
    n, T = tmpl.shape
    nk = k.shape[1]
    out = np.empty((n, nk))
    tz = np.empty(T)
    for i in range(n):
        ts = 0.0
        for q in range(T):
            ts += tmpl[i, q]
        tm = ts / T
        tn2 = 0.0
        for q in range(T):
            tz[q] = tmpl[i, q] - tm
            tn2 += tz[q] * tz[q]
        tn = math.sqrt(tn2)
        for jj in range(nk):
            k0 = k[i, jj]
            ws = 0.0
            for q in range(T):
                ws += p[k0 + q]
            mean = ws / T
            var = 0.0
            num = 0.0
            for q in range(T):
                dv = p[k0 + q] - mean
                var += dv * dv
                num += dv * tz[q]
            if var <= 1e-10 * T * (mean * mean + 1.0):
                out[i, jj] = 0.0
            else:
                out[i, jj] = num / (math.sqrt(var) * tn)
    return out


@njit(cache=True, nogil=True)
def dip_fit(p, c_in, L_in, blur_px, hw, iterations, fit_length):  # pragma: no cover - compiled
    """Kernel of :func:`mono_core.markers.subpixel_fit`: per marker Gauss-Newton on (B, A, c[, L]).

    Returns ``(centre, depth, crlb_unit, length, residual_rms)`` (n,) each, with NaN for failed markers
    (``length`` is returned as iterated, also for failed markers, like the array code did).
    """
    n = c_in.size
    P = p.size
    npar = 4 if fit_length else 3
    sg = max(blur_px, 0.3)
    r2 = sg * _SQRT2
    kk = 1.0 / (sg * _SQRT2PI)
    W = 2 * hw + 1
    c_out = np.full(n, np.nan)
    depth_out = np.full(n, np.nan)
    unit_out = np.full(n, np.nan)
    L_out = np.empty(n)
    res_out = np.full(n, np.nan)
    J = np.empty((W, 4))
    yw = np.empty(W)
    JtJ = np.empty((npar, npar))
    Jty = np.empty(npar)
    for i in range(n):
        c = c_in[i]
        L = L_in[i]
        L0 = L
        bad = not math.isfinite(c) or not L > 1.0
        depth = np.nan
        unit = np.nan
        resid = np.nan
        for it in range(iterations):
            ci = 0 if bad else int(np.rint(c))
            if ci - hw < 0 or ci + hw >= P:
                bad = True
            ci = min(max(ci, hw), P - 1 - hw)
            cref = float(ci) if bad else c
            h = 0.5 * L + 3.0 * blur_px + 2.0
            for a_ in range(npar):
                Jty[a_] = 0.0
                for b_ in range(npar):
                    JtJ[a_, b_] = 0.0
            wsum = 0.0
            for o in range(W):
                idx = ci - hw + o
                x = idx - cref
                wgt = min(max(h + 0.5 - abs(x), 0.0), 1.0)
                a = (x + 0.5 * L) / r2
                b = (x - 0.5 * L) / r2
                m = 0.5 * (math.erf(a) - math.erf(b))
                ea = math.exp(-a * a)
                eb = math.exp(-b * b)
                J[o, 0] = wgt
                J[o, 1] = -(m * wgt)
                J[o, 2] = ((ea - eb) * kk) * wgt
                J[o, 3] = -((0.5 * (ea + eb) * kk) * wgt)
                yw[o] = p[idx] * wgt
                wsum += wgt
                for a_ in range(npar):
                    Jty[a_] += J[o, a_] * yw[o]
                    for b_ in range(npar):
                        JtJ[a_, b_] += J[o, a_] * J[o, b_]
            tr = 0.0
            for a_ in range(npar):
                tr += JtJ[a_, a_]
            det = np.linalg.det(JtJ)
            sing = not abs(det) > 1e-12 * abs(tr) ** npar
            M = np.eye(npar) if sing else JtJ
            inv = np.linalg.inv(M)
            sol = inv @ Jty
            A = sol[1]
            pos = A > 0.0
            Ap = A if pos else 1.0
            d = sol[2] / Ap if pos else np.nan
            unit = math.sqrt(max(inv[2, 2], 0.0)) / A if pos else np.nan
            depth = A
            fin = math.isfinite(d)
            if sing or not pos or not fin or abs(d) > 0.5 * L:
                bad = True
            if bad:
                c = np.nan
            else:
                c = c + min(max(d, -2.0), 2.0)
            if fit_length:
                dl = sol[3] / Ap
                if math.isnan(dl):
                    dl = 0.0
                dl = min(max(dl, -0.25 * L), 0.25 * L)
                L = min(max(L + dl, 0.5 * L0), 1.5 * L0)
            if it == iterations - 1:
                rs = 0.0
                for o in range(W):
                    f = 0.0
                    for a_ in range(npar):
                        f += J[o, a_] * sol[a_]
                    r = yw[o] - f
                    rs += r * r
                resid = math.sqrt(rs / max(wsum - npar, 1.0))
        L_out[i] = L
        if not bad:
            c_out[i] = c
            depth_out[i] = depth
            unit_out[i] = unit
            res_out[i] = resid
    return c_out, depth_out, unit_out, L_out, res_out


@njit(cache=True, nogil=True)
def _median_sorted(v):  # pragma: no cover - compiled
    v = np.sort(v)
    m = v.size // 2
    return v[m] if v.size % 2 else 0.5 * (v[m - 1] + v[m])


@njit(cache=True, nogil=True)
def robust_quadratic(s, centre, height, q2_prev):  # pragma: no cover - compiled
    """The centreline update of the tracking refit (:func:`refine_fast`).

    Fits ``centre(s) ~ c0 + c1 s + c2 s^2`` to the cross-section centres with a ridge (height > 0 and above
    half the median height), rejects outliers beyond ``max(0.4, 3.5 x 1.4826 x median |residual|)`` px and
    refits. Returns ``(code, coef (3,) per px^k, hmed, n_inliers, straightness_px)``: ``code`` 0 = fitted,
    1 = fewer than 6 ridge centres, 2 = fewer than 6 usable centres for a fit. ``straightness_px`` is the
    RMS deviation of the inlier centres from a straight chord, counting the total curvature
    ``q2_prev + c2`` (the previous centreline's plus this update's).
    """
    M = s.size
    coef = np.zeros(3)
    good = np.empty(M, dtype=np.bool_)
    n_good = 0
    for j in range(M):
        good[j] = math.isfinite(centre[j]) and height[j] > 0.0
        n_good += good[j]
    if n_good < 6:
        return 1, coef, np.nan, 0, np.nan
    hg = np.empty(n_good)
    q = 0
    for j in range(M):
        if good[j]:
            hg[q] = height[j]
            q += 1
    hmed = _median_sorted(hg)
    ok = np.empty(M, dtype=np.bool_)
    for j in range(M):
        ok[j] = good[j] and height[j] > 0.5 * hmed
    sc = 1.0
    for j in range(M):
        sc = max(sc, abs(s[j]))
    x = s / sc
    res = np.empty(M)
    tol = np.inf
    for it in range(2):  # fit, reject outliers (markers' shadows, vessels, highlights), refit
        n_ok = 0
        for j in range(M):
            n_ok += ok[j]
        if n_ok < 6:
            if it == 0:
                return 2, coef, hmed, n_ok, np.nan
            break
        A = np.zeros((3, 3))
        b = np.zeros(3)
        for j in range(M):
            if ok[j]:
                v0, v1, v2 = 1.0, x[j], x[j] * x[j]
                A[0, 0] += v0 * v0
                A[0, 1] += v0 * v1
                A[0, 2] += v0 * v2
                A[1, 1] += v1 * v1
                A[1, 2] += v1 * v2
                A[2, 2] += v2 * v2
                b[0] += v0 * centre[j]
                b[1] += v1 * centre[j]
                b[2] += v2 * centre[j]
        A[1, 0], A[2, 0], A[2, 1] = A[0, 1], A[0, 2], A[1, 2]
        coef = np.linalg.solve(A, b)
        for j in range(M):
            c = centre[j] if good[j] else np.inf
            res[j] = c - (coef[0] + coef[1] * x[j] + coef[2] * (x[j] * x[j]))
        if it == 0:
            ra = np.empty(n_ok)
            q = 0
            for j in range(M):
                if ok[j]:
                    ra[q] = abs(res[j])
                    q += 1
            tol = max(0.4, 3.5 * 1.4826 * _median_sorted(ra))
            for j in range(M):
                ok[j] = abs(res[j]) <= tol
    n_in = 0
    sx = 0.0
    sy = 0.0
    for j in range(M):
        ok[j] = abs(res[j]) <= tol
        if ok[j]:
            n_in += 1
            sx += x[j]
            sy += x[j] * x[j]
    straight = np.nan
    if n_in:
        mx, my = sx / n_in, sy / n_in
        sxy = 0.0
        sxx = 0.0
        for j in range(M):
            if ok[j]:
                xm = x[j] - mx
                sxy += xm * (x[j] * x[j] - my)
                sxx += xm * xm
        bb = sxy / max(sxx, 1e-12)
        q2x = q2_prev * sc * sc + coef[2]
        ss = 0.0
        for j in range(M):
            if ok[j]:
                xm = x[j] - mx
                rc = res[j] + q2x * ((x[j] * x[j] - my) - bb * xm)
                ss += rc * rc
        straight = math.sqrt(ss / n_in)
    out = np.empty(3)
    out[0] = coef[0]
    out[1] = coef[1] / sc
    out[2] = coef[2] / (sc * sc)
    return 0, out, hmed, n_in, straight


@njit(cache=True, nogil=True)
def ridge_fwhm(strip, t0, centre, height, cols):  # pragma: no cover - compiled
    """Full width at half maximum (px, linear crossings) of the ridge in columns ``cols`` of ``strip``
    (K, M) (rows at cross offsets ``t0 + i``), around ``centre`` with ``height`` above the background;
    NaN for a column whose half-maximum crossing is not inside the strip on both sides."""
    K = strip.shape[0]
    out = np.full(cols.size, np.nan)
    for q in range(cols.size):
        j = cols[q]
        c = centre[j]
        hj = height[j]
        if not (math.isfinite(c) and math.isfinite(hj)):
            continue
        k = 0
        best = np.inf
        for i in range(K):
            dv = abs(t0 + i - c)
            if dv < best:
                best, k = dv, i
        peak = strip[k, j]
        half = (peak - hj) + 0.5 * hj
        lo = k
        while lo > 0 and strip[lo, j] > half:
            lo -= 1
        hi = k
        while hi < K - 1 and strip[hi, j] > half:
            hi += 1
        if lo == 0 or hi == K - 1:
            continue
        xl = lo + (half - strip[lo, j]) / (strip[lo + 1, j] - strip[lo, j])
        xr = hi - (half - strip[hi, j]) / (strip[hi - 1, j] - strip[hi, j])
        out[q] = xr - xl
    return out


@njit(cache=True, nogil=True)
def profile_noise(p, exclude, block):  # pragma: no cover - compiled
    """Kernel of :func:`mono_core.markers.profile_noise` (``exclude`` (M,) bool; NaN when not enough)."""
    nb = p.size // block
    if nb < 6:
        return np.nan
    B = np.empty(nb)
    okb = np.empty(nb, dtype=np.bool_)
    for b in range(nb):
        acc = 0.0
        good = True
        for q in range(block):
            v = p[b * block + q]
            if not math.isfinite(v) or exclude[b * block + q]:
                good = False
            acc += v
        B[b] = acc
        okb[b] = good
    d = np.empty(nb - 1)
    n = 0
    for b in range(nb - 1):
        if okb[b] and okb[b + 1]:
            d[n] = B[b + 1] - B[b]
            n += 1
    if n < 5:
        return np.nan
    v = d[:n]
    med = _median_sorted(v)
    return 1.4826 * _median_sorted(np.abs(v - med)) / math.sqrt(2.0 * block)


@njit(cache=True, nogil=True)
def track_markers(prof, tmpl, k_pred, W, p_idx, L_start, blur_px, hw_fit, hwin, block):  # pragma: no cover
    """The tracking step of :meth:`mono_core.tracker.SutureTracker._measure_markers` (``fit`` estimator):
    NCC of each marker's template in its search window (``k_pred - W .. k_pred + W`` window starts), the
    best start, the dip fit from the prediction (1 iteration when every peak is within 1 sample of it, else
    2), the profile noise away from the markers and the honest sigma.

    Returns ``(noise, pos, sigma, ncc_peak, depth, lengths)``; ``pos`` in profile indices (NaN for a failed
    fit); ``noise`` NaN or <= 0 means no honest sigma (the caller reports it).
    """
    n = k_pred.size
    P = prof.size
    T = tmpl.shape[1]
    T2 = T // 2
    k = np.empty((n, 2 * W + 1), dtype=np.intp)
    for i in range(n):
        for q in range(2 * W + 1):
            k[i, q] = k_pred[i] - W + q
    rw = ncc_rows(prof, tmpl, k)
    start = np.empty(n)
    centres = np.empty(n, dtype=np.intp)
    rp = np.empty(n)
    all_near = True
    for i in range(n):
        jb = 0
        for q in range(1, 2 * W + 1):
            if rw[i, q] > rw[i, jb]:
                jb = q
        rp[i] = rw[i, jb]
        c = k_pred[i] - W + jb + T2
        centres[i] = c
        if abs(p_idx[i] - c) <= 1.0:
            start[i] = p_idx[i]
        else:
            start[i] = float(c)
            all_near = False
    iters = 1 if all_near else 2
    if P < 2 * hw_fit + 1:
        pos = np.full(n, np.nan)
        depth = np.full(n, np.nan)
        unit = np.full(n, np.nan)
        lengths = L_start.copy()
        resid = np.full(n, np.nan)
    else:
        c_in = start.copy()
        for i in range(n):
            if not (math.isfinite(c_in[i]) and L_start[i] > 1.0):
                c_in[i] = np.nan
        pos, depth, unit, lengths, resid = dip_fit(prof, c_in, L_start, blur_px, hw_fit, iters, True)
    excl = np.zeros(P, dtype=np.bool_)
    for i in range(n):
        lo = max(0, centres[i] - hwin)
        hi = min(P, centres[i] + hwin + 1)
        for q in range(lo, hi):
            excl[q] = True
    noise = profile_noise(prof, excl, block)
    sigma = np.empty(n)
    for i in range(n):
        if not math.isfinite(depth[i]):
            pos[i] = np.nan
        r = noise if math.isnan(resid[i]) else resid[i]
        sigma[i] = unit[i] * (r if r > 1.5 * noise else noise)
    return noise, pos, sigma, rp, depth, lengths


@njit(cache=True, nogil=True)
def refine_fast(img, channel, invert, ox, oy, ux, uy, q0, q1, q2, s, R, width_px):  # pragma: no cover
    """The tracking refit (the tracking counterpart of :func:`mono_core.line.refine_line`, called by
    :func:`track_line`) in one call: the cross-section strip
    (offsets ``-R..R``), one centroid pass around the prediction (a second one only where the ridge moved
    by more than 1 px), the robust quadratic and the thread width.

    Returns ``(code, coef (3,), hmed, n_inliers, straightness_px, width_px)``; ``code`` 0 = fitted,
    1 = no ridge, 2 = too few usable centres, 3 = strip too narrow (see :func:`robust_quadratic`).
    """
    t = np.arange(-R, R + 1).astype(np.float64)
    strip = strip_samples(img, channel, ox, oy, ux, uy, q0, q1, q2, s, t, invert)
    hw = min(0.5 * width_px + 3.0, R - 4.0)
    M = s.size
    if hw < 1.0:
        return 3, np.zeros(3), np.nan, 0, np.nan, np.nan
    centre, height = ridge_centres(strip, -float(R), hw, np.zeros(M), True, 3, 1)
    n_moved = 0
    for j in range(M):
        if not math.isfinite(centre[j]) or abs(centre[j]) > 1.0:
            n_moved += 1
    if n_moved:
        idx = np.empty(n_moved, dtype=np.intp)
        q = 0
        for j in range(M):
            if not math.isfinite(centre[j]) or abs(centre[j]) > 1.0:
                idx[q] = j
                q += 1
        sub = np.empty((strip.shape[0], n_moved))
        for q in range(n_moved):
            sub[:, q] = strip[:, idx[q]]
        c2, h2 = ridge_centres(sub, -float(R), min(0.5 * width_px + 1.5, R - 5.0), np.zeros(n_moved), False, 3, 2)
        for q in range(n_moved):
            centre[idx[q]] = c2[q]
            height[idx[q]] = h2[q]
    code, coef, hmed, n_in, straight = robust_quadratic(s, centre, height, q2)
    if code != 0:
        return code, coef, hmed, n_in, straight, np.nan
    n_c = 0
    for j in range(M):
        if math.isfinite(centre[j]) and height[j] > 0.0:
            n_c += 1
    cols = np.empty(n_c, dtype=np.intp)
    q = 0
    for j in range(M):
        if math.isfinite(centre[j]) and height[j] > 0.0:
            cols[q] = j
            q += 1
    w = ridge_fwhm(strip, -float(R), centre, height, cols)
    n_w = 0
    for v in w:
        if math.isfinite(v):
            n_w += 1
    width = np.nan
    if n_w:
        wf = np.empty(n_w)
        q = 0
        for v in w:
            if math.isfinite(v):
                wf[q] = v
                q += 1
        width = _median_sorted(wf)
    return 0, coef, hmed, n_in, straight, width


@njit(cache=True, nogil=True)
def profile_mean(img, channel, ox, oy, ux, uy, q0, q1, q2, s, t, invert):  # pragma: no cover - compiled
    """Mean over the rows ``t`` of :func:`strip_samples` (the multi-line profile), (M,); NaN where a line
    leaves the image."""
    strip = strip_samples(img, channel, ox, oy, ux, uy, q0, q1, q2, s, t, invert)
    K, M = strip.shape
    out = np.empty(M)
    for j in range(M):
        acc = 0.0
        for k in range(K):
            acc += strip[k, j]
        out[j] = acc / K
    return out


@njit(cache=True, nogil=True)
def profile_weighted(img, channel, ox, oy, ux, uy, q0, q1, q2, s, t, wt, invert):  # pragma: no cover - compiled
    """Weighted mean over the rows ``t`` (weights ``wt``) of :func:`strip_samples`, (M,); NaN where a line
    leaves the image. With unit weights the same operations (and values) as :func:`profile_mean`."""
    strip = strip_samples(img, channel, ox, oy, ux, uy, q0, q1, q2, s, t, invert)
    K, M = strip.shape
    ws = 0.0
    for k in range(K):
        ws += wt[k]
    out = np.empty(M)
    for j in range(M):
        acc = 0.0
        for k in range(K):
            acc += wt[k] * strip[k, j]
        out[j] = acc / ws
    return out


@njit(cache=True, nogil=True)
def profile_lines(width_px, fixed, margin_px):  # pragma: no cover - compiled
    """Cross offsets (px) and weights of the multi-line profile (:func:`mono_core.profile.profile_lines`):
    ``fixed`` >= 0: the lines ``-fixed..fixed`` at weight 1; else each line ``k`` (1 px apart) at weight
    ``clip(width / 2 - |k| - margin_px, 0, 1)`` (it fades in as it gets ``margin_px`` inside the thread edges
    and counts fully from ``margin_px + 1``); the centre line alone at weight 1 when no other line has weight
    (a thread narrower than ``2 (margin_px + 1)`` px, or an unknown width)."""
    if fixed >= 0:
        return np.arange(-fixed, fixed + 1).astype(np.float64), np.ones(2 * fixed + 1)
    half = 0.5 * width_px
    if not math.isfinite(half) or half - margin_px <= 1.0:
        return np.zeros(1), np.ones(1)
    kmax = int(math.ceil(half - margin_px)) - 1  # the outermost line of weight > 0
    t = np.arange(-kmax, kmax + 1).astype(np.float64)
    w = np.empty(t.size)
    for i in range(t.size):
        w[i] = min(max(half - abs(t[i]) - margin_px, 0.0), 1.0)
    return t, w


@njit(cache=True, nogil=True)
def dip_templates(lengths, size, sg):  # pragma: no cover - compiled
    """:func:`mono_core.markers.dip_templates`: ``1 - (erf((x + L/2) / sg) - erf((x - L/2) / sg)) / 2`` on
    ``x = -size//2 .. size//2``, one row per length."""
    half = size // 2
    out = np.empty((lengths.size, 2 * half + 1))
    for i in range(lengths.size):
        h = lengths[i] / 2.0
        for j in range(2 * half + 1):
            x = float(j - half)
            out[i, j] = 1.0 - 0.5 * (math.erf((x + h) / sg) - math.erf((x - h) / sg))
    return out


@njit(cache=True, nogil=True)
def cross_sections(start, stop, num, pred, min_dist):  # pragma: no cover - compiled
    """``np.linspace(start, stop, num)`` (the same operations) without the positions closer than ``min_dist``
    to a predicted marker ``pred`` (the tracker's cross-sections between the markers)."""
    step = (stop - start) / (num - 1)
    out = np.empty(num)
    n = 0
    for i in range(num):
        v = stop if i == num - 1 else float(i) * step + start
        d = np.inf
        for p in pred:
            d = min(d, abs(v - p))
        if not d < min_dist:
            out[n] = v
            n += 1
    return out[:n].copy()


@njit(cache=True, nogil=True)
def step_gate(s_m, rp, depth, ncc_min, depth_min, s_prev, len_prev, lengths):  # pragma: no cover - compiled
    """The tracker's per-step bookkeeping: which markers are usable (finite, correlation >= ``ncc_min``, dip
    deeper than ``depth_min``), whether the usable ones changed order, the largest relative change of their
    gaps, and the new positions, velocities and band lengths (the previous ones where a marker is unusable).
    Returns ``(ok, n_ok, order_changed, change, s_new, velocity, lengths_new)``."""
    n = s_m.size
    ok = np.empty(n, dtype=np.bool_)
    s_new = s_prev.copy()
    vel = np.zeros(n)
    len_new = len_prev.copy()
    n_ok = 0
    order_changed = False
    change = 0.0
    j = -1
    for k in range(n):
        ok[k] = math.isfinite(s_m[k]) and rp[k] >= ncc_min and depth[k] > depth_min
        if not ok[k]:
            continue
        n_ok += 1
        s_new[k] = s_m[k]
        vel[k] = s_m[k] - s_prev[k]
        len_new[k] = lengths[k]
        if j >= 0:
            g_new = s_m[k] - s_m[j]
            if g_new <= 0.0:
                order_changed = True
            change = max(change, abs(g_new / (s_prev[k] - s_prev[j]) - 1.0))
        j = k
    return ok, n_ok, order_changed, change, s_new, vel, len_new


@njit(cache=True, nogil=True)
def profile_half_width(width_px, current, fixed):  # pragma: no cover - compiled
    """``N`` of the multi-line profile: ``fixed`` when >= 0, else the lines that stay 1.6 px (2 blur sigma)
    inside the thread edges, ``floor(width / 2 - 1.6)`` (>= 0); with a ``current`` N (>= 0; -1 = none) it
    changes only once that is 0.2 px past the next integer (hysteresis)."""
    if fixed >= 0:
        return fixed
    target = width_px / 2.0 - 1.6
    if current < 0 or target >= current + 1.2 or target < current - 0.2:
        return max(0, int(math.floor(target)))
    return current


@njit(cache=True, nogil=True)
def marker_templates(lengths, size, blur_px, cache_len, cache_tmpl):  # pragma: no cover - compiled
    """Per-marker templates of odd ``size`` for band ``lengths`` (:func:`dip_templates`): ``cache_tmpl``
    (made for ``cache_len``) unless the count or size differs or a length changed by more than 1 %.
    Returns ``(templates, rebuilt)``."""
    n = lengths.size
    rebuilt = cache_len.size != n or cache_tmpl.shape[1] != size
    if not rebuilt:
        for k in range(n):
            if abs(lengths[k] / cache_len[k] - 1.0) > 0.01:
                rebuilt = True
    if rebuilt:
        return dip_templates(lengths, size, max(blur_px, 0.3) * _SQRT2), True
    return cache_tmpl, False


@njit(cache=True, nogil=True)
def track_line(img, ch, inv, ox, oy, ux, uy, q0, q1, q2, pred, L, n_cs, search_px, width_prev, half_width_prev,
               half_width_fixed, s_lo, s_hi, min_inlier_frac):  # pragma: no cover - compiled
    """The line half of a tracking step (:meth:`mono_core.tracker.SutureTracker._track_frame`), with the same
    operations as the Python it replaces: the cross-sections between the predicted markers ``pred``, the
    refit (:func:`refine_fast`), the line-shift gate, the width follow-up (smoothed over ~4 frames) and the
    profile half-width (``half_width_fixed`` >= 0, else from the width with 0.2 px hysteresis).

    Returns ``(code, value, quad (3,), height, straightness_px, inlier_frac, width_px, half_width, sag_px)``;
    ``code`` 0 = refitted, 1 = strip too narrow, 2 = no ridge, 3 = centre not consistent (``value`` = the
    inlier fraction), 4 = the line moved more than ``search_px`` (``value`` = the shift, px).
    """
    n = pred.size
    margin = 2.0 * L
    s_cs = cross_sections(pred[0] - margin, pred[n - 1] + margin, n_cs, pred, 0.5 * L + 3.0)
    R = int(math.ceil(search_px + width_prev / 2 + 4))
    code, coef, hmed, n_in, straight, w_raw = refine_fast(img, ch, inv, ox, oy, ux, uy, q0, q1, q2, s_cs, R,
                                                          width_prev)
    frac = float(n_in) / s_cs.size
    quad = np.array([q0 + coef[0], q1 + coef[1], q2 + coef[2]])
    if code == 3:
        return 1, 0.0, quad, hmed, straight, frac, np.nan, 0, 0.0
    if code == 1:
        return 2, 0.0, quad, hmed, straight, frac, np.nan, 0, 0.0
    if code == 2 or frac < min_inlier_frac:
        return 3, frac, quad, hmed, straight, frac, np.nan, 0, 0.0
    d0, d1, d2 = quad[0] - q0, quad[1] - q1, quad[2] - q2  # same reference line: the offsets subtract
    shift = 0.0
    for k in range(n):
        shift = max(shift, abs(d0 + pred[k] * (d1 + pred[k] * d2)))
    if shift > search_px:
        return 4, shift, quad, hmed, straight, frac, np.nan, 0, 0.0
    width = width_prev
    if math.isfinite(w_raw):
        width = width + 0.25 * (w_raw - width)
    hw = profile_half_width(width, half_width_prev, half_width_fixed)
    half = 0.5 * (s_hi - s_lo)  # sagitta over the thread seen at acquisition
    return 0, 0.0, quad, hmed, straight, frac, width, hw, abs(quad[2]) * half * half


@njit(cache=True, nogil=True)
def track_markers_fit(img, ch, inv, ox, oy, ux, uy, q0, q1, q2, s0, s1, pred, L, search_px, t, wt, tmpl,
                      len_prev, blur):  # pragma: no cover - compiled
    """The marker half of a tracking step with the ``fit`` estimator, as
    :meth:`mono_core.tracker.SutureTracker._measure_markers` computes it: the multi-line profile (lines at
    cross offsets ``t``, weights ``wt``: :func:`profile_lines`) along the refitted line over ``[s0, s1]``
    (integer samples; trimmed to its finite run), then :func:`track_markers` with each marker's template
    ``tmpl`` (n, T) (:func:`marker_templates`).

    Returns ``(code, s_m, sigma, ncc_peak, depth, lengths)``; ``code`` 0 = measured,
    5 = the profile leaves the image, 6 = a marker is predicted outside the profile, 7 = no profile noise.
    """
    n = pred.size
    tmpl_size = tmpl.shape[1]
    e1 = np.empty(0)
    s = np.arange(math.floor(s0), math.ceil(s1) + 1.0)
    prof = profile_weighted(img, ch, ox, oy, ux, uy, q0, q1, q2, s, t, wt, inv)
    n_good, first, last = 0, -1, -1
    for j in range(prof.size):
        if math.isfinite(prof[j]):
            n_good += 1
            if first < 0:
                first = j
            last = j
    if n_good < prof.size:  # keep the finite middle run
        if n_good < tmpl_size + 8 or last - first + 1 != n_good:
            return 5, e1, e1, e1, e1, e1
        s = s[first: last + 1].copy()
        prof = prof[first: last + 1].copy()
    T2 = tmpl_size // 2
    n_r = prof.size - tmpl_size + 1
    p_idx = pred - s[0]
    k_pred = np.empty(n, dtype=np.intp)
    for k in range(n):
        k_pred[k] = int(np.rint(p_idx[k])) - T2
    W = int(math.ceil(search_px))
    if k_pred.min() - W < 2 or k_pred.max() + W >= n_r - 2:
        return 6, e1, e1, e1, e1, e1
    hw_fit = int(math.ceil(max(len_prev.max(), 1.0) / 2.0 + 3.0 * blur + 2.0))
    noise, pos, sigma, rp, depth, lengths = track_markers(prof, tmpl, k_pred, W, p_idx, len_prev, blur, hw_fit,
                                                          int(math.ceil(L / 2 + 4)), 4)
    if not (math.isfinite(noise) and noise > 0):
        return 7, e1, e1, e1, e1, e1
    return 0, s[0] + pos, sigma, rp, depth, lengths


# ------------------------------------------------------------------------------------------ lattice and gate
# (issue 10: partial visibility; their plain-numpy references are in mono_core._reference)

@njit(cache=True, nogil=True)
def _solve3(M, v):  # pragma: no cover - compiled
    """Solve a 3x3 system by Cramer's rule; (ok, x)."""
    det = (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]) - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
           + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))
    x = np.zeros(3)
    if not (abs(det) > 1e-300) or not math.isfinite(det):
        return False, x
    for j in range(3):
        A = M.copy()
        for i in range(3):
            A[i, j] = v[i]
        x[j] = (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]) - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
                + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0])) / det
    return True, x


@njit(cache=True, nogil=True)
def lattice_fit(ids, s, w, c_prior, iterations):  # pragma: no cover - compiled
    """:func:`mono_core.lattice.fit_lattice` (weighted projective lattice ``s = (a k + b) / (c k + 1)``, ``k``
    from the weighted mean identity ``k0``) by normal equations: ``(ok, a, b, c, k0, rms)``. Two distinct
    identities: ``c = c_prior`` fixed (0 for an affine lattice)."""
    n = ids.size
    if n < 2:
        return False, 0.0, 0.0, 0.0, 0.0, np.nan
    sw = 0.0
    swk = 0.0
    n_distinct = 1
    for i in range(n):
        sw += w[i]
        swk += w[i] * ids[i]
        if i > 0 and ids[i] != ids[i - 1]:
            n_distinct += 1
    if n_distinct < 2:
        return False, 0.0, 0.0, 0.0, 0.0, np.nan
    k0 = swk / sw
    if n_distinct == 2:
        c = c_prior
        # min sum w (a kk + b - s (c kk + 1))^2
        s00 = s01 = s11 = r0 = r1 = 0.0
        for i in range(n):
            kk = ids[i] - k0
            y = s[i] * (c * kk + 1.0)
            s00 += w[i] * kk * kk
            s01 += w[i] * kk
            s11 += w[i]
            r0 += w[i] * kk * y
            r1 += w[i] * y
        det = s00 * s11 - s01 * s01
        if not abs(det) > 1e-300:
            return False, 0.0, 0.0, 0.0, 0.0, np.nan
        a = (r0 * s11 - r1 * s01) / det
        b = (s00 * r1 - s01 * r0) / det
        return True, a, b, c, k0, np.nan
    M = np.zeros((3, 3))
    v = np.zeros(3)
    row = np.zeros(3)
    for i in range(n):
        kk = ids[i] - k0
        row[0], row[1], row[2] = kk, 1.0, -kk * s[i]
        for p in range(3):
            v[p] += w[i] * row[p] * s[i]
            for q in range(3):
                M[p, q] += w[i] * row[p] * row[q]
    ok, x = _solve3(M, v)
    if not ok:
        return False, 0.0, 0.0, 0.0, 0.0, np.nan
    a, b, c = x[0], x[1], x[2]
    for _ in range(iterations):
        M[:, :] = 0.0
        v[:] = 0.0
        for i in range(n):
            kk = ids[i] - k0
            den = c * kk + 1.0
            if den <= 0.05:
                return False, 0.0, 0.0, 0.0, 0.0, np.nan
            pred = (a * kk + b) / den
            row[0], row[1], row[2] = kk / den, 1.0 / den, -pred * kk / den
            r = s[i] - pred
            for p in range(3):
                v[p] += w[i] * row[p] * r
                for q in range(3):
                    M[p, q] += w[i] * row[p] * row[q]
        ok, x = _solve3(M, v)
        if not ok:
            return False, 0.0, 0.0, 0.0, 0.0, np.nan
        a, b, c = a + x[0], b + x[1], c + x[2]
    ss = 0.0
    for i in range(n):
        kk = ids[i] - k0
        den = c * kk + 1.0
        if den <= 0.05 or not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
            return False, 0.0, 0.0, 0.0, 0.0, np.nan
        r = s[i] - (a * kk + b) / den
        ss += r * r
    return True, a, b, c, k0, math.sqrt(ss / n)


@njit(cache=True, nogil=True)
def lattice_residuals(ids, s):  # pragma: no cover - compiled
    """Equal-weight lattice fit of ``(ids, s)`` (>= 3 distinct ids): ``(ok, residuals, 1 - leverage)``, the
    per-frame terms of :class:`mono_core.noise.ExcessNoise` (:func:`mono_core.lattice.lattice_leverage`)."""
    n = ids.size
    r = np.zeros(n)
    q = np.ones(n)
    w = np.ones(n)
    ok, a, b, c, k0, _ = lattice_fit(ids, s, w, 0.0, 2)
    if not ok or n < 3:
        return False, r, q
    J = np.zeros((n, 3))
    M = np.zeros((3, 3))
    for i in range(n):
        kk = ids[i] - k0
        den = c * kk + 1.0
        pred = (a * kk + b) / den
        r[i] = s[i] - pred
        J[i, 0], J[i, 1], J[i, 2] = kk / den, 1.0 / den, -pred * kk / den
        for p in range(3):
            for qq in range(3):
                M[p, qq] += J[i, p] * J[i, qq]
    e = np.zeros(3)
    cols = np.zeros((3, 3))
    for j in range(3):
        e[:] = 0.0
        e[j] = 1.0
        good, x = _solve3(M, e)
        if not good:
            return False, r, q
        cols[:, j] = x
    for i in range(n):
        h = 0.0
        for p in range(3):
            for qq in range(3):
                h += J[i, p] * cols[p, qq] * J[i, qq]
        q[i] = min(1.0, max(0.0, 1.0 - h))
    return True, r, q


@njit(cache=True, nogil=True)
def saturated_counts(img, ch, ox, oy, ux, uy, q0, q1, q2, s_m, mlen, half_width, level):  # pragma: no cover
    """Pixels ``>= level`` of channel ``ch`` (not inverted) over each band ``s_m +- (mlen / 2 + 3)`` (15 samples
    along) and the profile's lines ``-half_width - 1 .. half_width + 1`` across: (m,) float64. As
    :meth:`mono_core.tracker.SutureTracker._saturated` (its numpy reference)."""
    m = s_m.size
    t = np.arange(-half_width - 1, half_width + 2).astype(np.float64)
    out = np.zeros(m)
    s = np.empty(15)
    for j in range(m):
        h = 0.5 * mlen[j] + 3.0
        for k in range(15):
            s[k] = s_m[j] + h * (-1.0 + k * (2.0 / 14.0))
        v = strip_samples(img, ch, ox, oy, ux, uy, q0, q1, q2, s, t, False)
        cnt = 0
        for a in range(v.shape[0]):
            for b in range(v.shape[1]):
                if v[a, b] >= level:
                    cnt += 1
        out[j] = cnt
    return out


@njit(cache=True, nogil=True)
def excess_solve(d2, A, B, clip, target):  # pragma: no cover - compiled
    """The excess ``e`` (px) with ``mean(min(d2 / (A + B e^2), clip)) = target`` (bisection; 0 when the
    propagated variances already explain ``d2``): :meth:`mono_core.noise.ExcessNoise._estimate`."""
    n = d2.size

    def stat(e2):
        acc = 0.0
        for i in range(n):
            acc += min(d2[i] / (A[i] + B[i] * e2), clip)
        return acc / n - target

    if stat(0.0) <= 0.0:
        return 0.0
    tmp = np.empty(n)
    for i in range(n):
        tmp[i] = d2[i] / B[i]
    lo, hi = 0.0, float(np.median(tmp)) + 1e-12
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


@njit(cache=True, nogil=True)
def scale_solve(d2, A, clip, target, f2_min):  # pragma: no cover - compiled
    """The factor ``f`` (<= 1) with ``mean(min(d2 / (f^2 A), clip)) = target`` (bisection on ``f^2`` within
    ``[f2_min, 1]``): how much smaller than propagated the jitter is, when :func:`excess_solve` finds no excess
    (:meth:`mono_core.noise.ExcessNoise.update`)."""
    n = d2.size

    def stat(f2):
        acc = 0.0
        for i in range(n):
            acc += min(d2[i] / (A[i] * f2), clip)
        return acc / n - target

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


@njit(cache=True, nogil=True)
def _median_of(v, mask):  # pragma: no cover - compiled
    n = 0
    for i in range(v.size):
        if mask[i]:
            n += 1
    tmp = np.empty(n)
    n = 0
    for i in range(v.size):
        if mask[i]:
            tmp[n] = v[i]
            n += 1
    return float(np.median(tmp))


@njit(cache=True, nogil=True)
def _relative(v, ref, acc):  # pragma: no cover - compiled
    m = v.size
    q = np.empty(m)
    ok = np.zeros(m, dtype=np.bool_)
    any_ok = False
    for j in range(m):
        q[j] = v[j] / ref[j] if ref[j] != 0.0 else (np.inf if v[j] != 0.0 else np.nan)
        ok[j] = acc[j] and math.isfinite(q[j])
        any_ok = any_ok or ok[j]
    out = np.ones(m)
    if not any_ok:
        return out
    med = _median_of(q, ok)
    for j in range(m):
        if math.isfinite(q[j]):
            out[j] = q[j] / med
    return out


#: The gate's jump test (code 8) tolerates this fraction of the markers' common miss of the prediction on top
#: of ``max_change`` of a gap: when the thread accelerates along its line, the near markers of an oblique thread
#: move more in the image than the far ones (leave_view, 90 frames: a miss of 23 px spread by +-21 % over the
#: markers, the depth ratio of the thread's ends); a marker on a wrong dip is off by more than that
MISS_SPREAD = 0.25


@njit(cache=True, nogil=True)
def gate_markers(s_m, sigma, rp, depth, mlen, sat, pred, ids, seen, depth_ref, len_ref, sigma_ref, lat_resid,
                 s_all, ncc_min, depth_min, lim_d, lim_l, lim_s, max_change, c_prior):  # pragma: no cover
    """The per-marker gate of a tracking step (:meth:`mono_core.tracker.SutureTracker._gate`, whose numpy
    reference is :func:`mono_core._reference.gate_markers`): per measured marker a code (0 accepted; 1 no dip
    fit, 2 correlation, 3 shallow dip, 4 depth ratio, 5 band length ratio, 6 fit residual ratio, 7 glare,
    8 jump against the others, 9 the gap of the only two changed, 10 coming back off the lattice) and the value
    behind it (``value2``: the tolerance of code 10). ``depth_ref``, ``len_ref``, ``sigma_ref``, ``lat_resid``
    and ``seen`` are per identity (``ids`` index them); ``s_all`` the previous abscissae of every identity."""
    m = s_m.size
    code = np.zeros(m, dtype=np.int64)
    val = np.zeros(m)
    val2 = np.zeros(m)
    acc = np.ones(m, dtype=np.bool_)
    for j in range(m):
        if not (math.isfinite(s_m[j]) and math.isfinite(depth[j]) and math.isfinite(sigma[j]) and sigma[j] > 0):
            code[j], acc[j] = 1, False
        elif not rp[j] >= ncc_min:
            code[j], val[j], acc[j] = 2, rp[j], False
        elif not depth[j] > depth_min:
            code[j], val[j], acc[j] = 3, depth[j], False
    n_acc = 0
    for j in range(m):
        if acc[j]:
            n_acc += 1
    if n_acc == 0:
        return code, val, val2
    dref = np.empty(m)
    lref = np.empty(m)
    sref = np.empty(m)
    for j in range(m):
        dref[j] = depth_ref[ids[j]]
        lref[j] = len_ref[ids[j]]
        sref[j] = sigma_ref[ids[j]]
    dq = _relative(depth, dref, acc)
    lq = _relative(mlen, lref, acc)
    sq = _relative(sigma, sref, acc)
    for j in range(m):
        if not acc[j]:
            continue
        if not (1.0 / lim_d <= dq[j] <= lim_d):
            code[j], val[j] = 4, dq[j]
        elif abs(lq[j] - 1.0) > lim_l:
            code[j], val[j] = 5, lq[j]
        elif sq[j] > lim_s:
            code[j], val[j] = 6, sq[j]
    for j in range(m):
        if code[j] != 0:
            acc[j] = False
    n_acc = 0
    for j in range(m):
        if acc[j]:
            n_acc += 1
    if n_acc > 0:
        base = _median_of(sat, acc)
        for j in range(m):
            if acc[j] and sat[j] >= 3.0 and sat[j] > 2.0 * base + 2.0:
                code[j], val[j], acc[j] = 7, sat[j], False
    # local gap at each identity (np.interp of the gaps at their mid-identities)
    G = s_all.size - 1
    local = np.empty(m)
    for j in range(m):
        if G < 1:
            local[j] = np.inf
            continue
        k = float(ids[j])
        if k <= 0.5:
            local[j] = abs(s_all[1] - s_all[0])
        elif k >= G - 0.5:
            local[j] = abs(s_all[G] - s_all[G - 1])
        else:
            i0 = int(math.floor(k - 0.5))
            f = k - 0.5 - i0
            local[j] = abs(s_all[i0 + 1] - s_all[i0]) * (1.0 - f) + abs(s_all[i0 + 2] - s_all[i0 + 1]) * f
    n_acc = 0
    for j in range(m):
        if acc[j]:
            n_acc += 1
    disp = s_m - pred
    if n_acc >= 3:
        med = _median_of(disp, acc)
        for j in range(m):
            if acc[j] and abs(disp[j] - med) > max_change * local[j] + MISS_SPREAD * abs(med):
                code[j], val[j], acc[j] = 8, disp[j] - med, False
    elif n_acc == 2:
        j0, j1 = -1, -1
        for j in range(m):
            if acc[j]:
                if j0 < 0:
                    j0 = j
                else:
                    j1 = j
        change = abs((s_m[j1] - s_m[j0]) / (pred[j1] - pred[j0]) - 1.0)
        if change > max_change:
            code[j0], val[j0], acc[j0] = 9, change, False
            code[j1], val[j1], acc[j1] = 9, change, False
    n_back, n_stay = 0, 0
    for j in range(m):
        if acc[j]:
            if seen[ids[j]]:
                n_stay += 1
            else:
                n_back += 1
    if n_back > 0 and n_stay >= 2:
        ks = np.empty(n_stay)
        ss = np.empty(n_stay)
        ws = np.empty(n_stay)
        q = 0
        for j in range(m):
            if acc[j] and seen[ids[j]]:
                ks[q] = ids[j]
                ss[q] = s_m[j] - lat_resid[ids[j]]
                ws[q] = 1.0 / (sigma[j] * sigma[j])
                q += 1
        ok, a, b, c, k0, _ = lattice_fit(ks, ss, ws, c_prior, 2)
        if ok:
            for j in range(m):
                if acc[j] and not seen[ids[j]]:
                    kk = ids[j] - k0
                    off = s_m[j] - (a * kk + b) / (c * kk + 1.0) - lat_resid[ids[j]]
                    tol = 1.0 + 4.0 * sigma[j] + 0.02 * local[j]
                    if abs(off) > tol:
                        code[j], val[j], val2[j], acc[j] = 10, off, tol, False
    return code, val, val2


@njit(cache=True, nogil=True)
def markers_in_view(ox, oy, ux, uy, q0, q1, q2, pred, lengths, L, W, margin, width, height):  # pragma: no cover
    """Which predicted markers have their search and fit window (``pred +- (max(length, L) + W + 10)`` along
    the centreline) inside the image shrunk by ``margin``: (n,) bool (the tracker's "out of view" test)."""
    n = pred.size
    out = np.empty(n, dtype=np.bool_)
    nx, ny = -uy, ux
    for k in range(n):
        reach = max(lengths[k], L) + W + 10.0
        good = True
        for sgn in (-1.0, 1.0):
            s = pred[k] + sgn * reach
            d = q0 + s * (q1 + s * q2)
            x = ox + s * ux + d * nx
            y = oy + s * uy + d * ny
            if not (x >= margin and x <= width - 1 - margin and y >= margin and y <= height - 1 - margin):
                good = False
        out[k] = good
    return out


@njit(cache=True, nogil=True)
def track_state(s_prev, pred, lengths_prev, depth_ref, sigma_ref, lat_resid, lat_c, ids_acc, s_acc, sig_acc,
                len_acc, depth_acc):  # pragma: no cover - compiled
    """The new per-identity state of a tracking step (:meth:`mono_core.tracker.SutureTracker._track_frame`):
    measured markers where they are, the others on the lattice of the measured ones (each with its own running
    residual); velocities, band lengths, running depth and sigma (smoothing 0.2), the running lattice residual
    (0.3, from fits of >= 4 markers) and the perspective term (>= 3 markers).
    Returns ``(s_new, velocity, lengths, seen, depth_ref, sigma_ref, lat_resid, lat_c)``."""
    n = s_prev.size
    m = ids_acc.size
    w = np.empty(m)
    ss = np.empty(m)
    kk = np.empty(m)
    for j in range(m):
        w[j] = 1.0 / (sig_acc[j] * sig_acc[j])
        ss[j] = s_acc[j] - lat_resid[ids_acc[j]]
        kk[j] = ids_acc[j]
    ok, a, b, c, k0, _ = lattice_fit(kk, ss, w, lat_c, 2)
    s_new = pred.copy()
    if ok:
        for i in range(n):
            x = i - k0
            s_new[i] = (a * x + b) / (c * x + 1.0) + lat_resid[i]
    vel = np.zeros(n)
    lengths = lengths_prev.copy()
    seen = np.zeros(n, dtype=np.bool_)
    d_ref = depth_ref.copy()
    s_ref = sigma_ref.copy()
    resid = lat_resid.copy()
    for j in range(m):
        i = ids_acc[j]
        s_new[i] = s_acc[j]
        vel[i] = s_acc[j] - s_prev[i]
        lengths[i] = len_acc[j]
        seen[i] = True
        d_ref[i] = d_ref[i] + 0.2 * (depth_acc[j] - d_ref[i]) if math.isfinite(d_ref[i]) else depth_acc[j]
        s_ref[i] = s_ref[i] + 0.2 * (sig_acc[j] - s_ref[i]) if math.isfinite(s_ref[i]) else sig_acc[j]
    c_new = lat_c
    if m >= 3:
        ok2, a2, b2, c2, k02, _ = lattice_fit(kk, s_acc, w, 0.0, 2)
        if ok2:
            c_new = c2
            if m >= 4:  # 3 markers fit any lattice exactly: no residual to learn from
                for j in range(m):
                    x = kk[j] - k02
                    r = s_acc[j] - (a2 * x + b2) / (c2 * x + 1.0)
                    i = ids_acc[j]
                    resid[i] += 0.3 * (r - resid[i])
    return s_new, vel, lengths, seen, d_ref, s_ref, resid, c_new


@njit(cache=True, nogil=True)
def excess_from_ring(R, QV, Q, key, t_last, n_frames, window, lag, clip, target, min_samples,
                     f2_min):  # pragma: no cover - compiled
    """The excess noise estimate of :class:`mono_core.noise.ExcessNoise` from its ring buffers (frame ``t`` in
    row ``t % S``; per identity: lattice residual ``R``, ``(1 - h) sigma^2`` ``QV``, ``1 - h`` ``Q``, NaN when not
    measured; ``key``: the frame's set of identities, -1 when unusable): over the last ``window`` frames, the
    second difference (lag 1) and the third difference (lag ``lag``) of every marker measured in all the frames
    involved, when those frames measured the same set; the larger of the two :func:`excess_solve` estimates
    (NaN when fewer than ``min_samples`` terms). Returns ``(excess, scale)``: ``scale`` (<= 1, >= ``sqrt(f2_min)``)
    is the larger of the two :func:`scale_solve` factors when neither difference shows an excess, else 1 (NaN
    with the excess)."""
    S, n = R.shape
    best = np.nan
    best_f = np.nan
    for pat in range(2):
        if pat == 0:
            offs = np.array([0, 1, 2])
            coef = np.array([1.0, -2.0, 1.0])
        else:
            offs = np.array([0, lag, 2 * lag, 3 * lag])
            coef = np.array([1.0, -3.0, 3.0, -1.0])
        span = offs[-1]
        cap = window * n
        d2 = np.empty(cap)
        A = np.empty(cap)
        B = np.empty(cap)
        m = 0
        t0 = max(t_last - window + 1, t_last - n_frames + 1 + span)
        for t in range(t0, t_last + 1):
            k0 = key[t % S]
            if k0 < 0:
                continue
            same = True
            for o in offs[1:]:
                if key[(t - o) % S] != k0:
                    same = False
            if not same:
                continue
            for i in range(n):
                if not math.isfinite(R[t % S, i]):
                    continue
                d = 0.0
                a = 0.0
                b = 0.0
                for j in range(offs.size):
                    row = (t - offs[j]) % S
                    d += coef[j] * R[row, i]
                    a += coef[j] * coef[j] * QV[row, i]
                    b += coef[j] * coef[j] * Q[row, i]
                if b > 1e-3 and m < cap:
                    d2[m], A[m], B[m] = d * d, a, b
                    m += 1
        if m >= min_samples:
            e = excess_solve(d2[:m], A[:m], B[:m], clip, target)
            if not math.isfinite(best) or e > best:
                best = e
            f = 1.0 if e > 0.0 else scale_solve(d2[:m], A[:m], clip, target, f2_min)
            if not math.isfinite(best_f) or f > best_f:
                best_f = f
    if math.isfinite(best) and best > 0.0:
        best_f = 1.0
    return best, best_f
