"""Diagnosis of the slow along-thread drift of the per-view marker centres (issue 10; see docs/conditions.md).

Tracks the views of a scenario with :class:`mono_core.tracker.SutureTracker` (frames cached by
``bench/bench_mono_precision.py --cache``), keeps each frame's tracked line, then re-localises every marker from
the tracker's own centre on the same line with variants of the profile sampling and of the dip fit, and splits
each variant's along-thread errors as ``bench_mono_precision`` does (const / drift / jitter, px). For the
tracker's own errors it also regresses the slow part (const removed) on the candidate causes: the sub-pixel phase
of the marker in the image (pixel locking), the thread's image angle and out-of-plane angle, the line's offset
across the thread from the true band centre. A row ``name@flat`` (or ``name@key=value;...``) re-renders the
scenario with its look changed (``flat``: a uniform tissue), to find which part of a look causes an error.
Variants (``--variants``): ``tracker`` (the tracker's own profile, re-fitted), ``bilinear`` / ``cubic`` /
``lanczos`` / ``spline`` / ``super:<interp>`` (sampling), ``hw<N>`` (N lines), ``fit:<opts>`` (dip-fit options:
``ramp``, ``dramp``, ``fblur``, ``wide<px>``), ``wl*`` (lines weighted by their residual about the central
lines), ``clut<k>`` / ``cside<d>`` (tissue lines beside the thread regressed out), ``tw<w>`` / ``core`` /
``fade<A|B>`` (fixed taper, denser core, lines faded in with their distance inside the edges). See
docs/conditions.md, "The slow drift".

Usage: ``./dev run python bench/diag_mono_drift.py --cache /tmp/prec_cache --only random0,defocus``;
``--pixel-locking``: the synthetic pixel-locking check alone.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_mono_precision import band_centres_px, decompose, frames_of, scenario, smooth  # noqa: E402


def _channel_plane(img, chan):
    plane = img[..., chan.index].astype(np.float32) if img.ndim == 3 else img.astype(np.float32)
    return 255.0 - plane if chan.invert else plane


def sample_profile(plane, line, s, t, method):
    """Mean over the cross offsets ``t`` of samples at arc ``s``: (M,) with the interpolant ``method``."""
    d = line.offset(s)[None, :] + t[:, None]
    u, n = line.direction, line.normal
    x = (line.origin_px[0] + s[None, :] * u[0] + d * n[0]).astype(np.float32)
    y = (line.origin_px[1] + s[None, :] * u[1] + d * n[1]).astype(np.float32)
    flag = {"bilinear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC, "lanczos": cv2.INTER_LANCZOS4}[method]
    v = cv2.remap(plane, x, y, flag, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    return v.astype(np.float64).mean(axis=0)


def spline_profile(coef, line, s, t):
    from scipy.ndimage import map_coordinates

    d = line.offset(s)[None, :] + t[:, None]
    u, n = line.direction, line.normal
    x = line.origin_px[0] + s[None, :] * u[0] + d * n[0]
    y = line.origin_px[1] + s[None, :] * u[1] + d * n[1]
    v = map_coordinates(coef, [y.ravel(), x.ravel()], order=3, prefilter=False, mode="nearest").reshape(x.shape)
    return v.mean(axis=0)


def dip_fit_py(prof, c0, L0, *, blur=1.0, ramp=False, depth_ramp=False, free_blur=False, extra=0.0,
               win_blur=None, outer=3):
    """A flexible numpy dip fit (for the diagnosis): ``B + G x - (A + H x) m(x; c, L, blur)``, ``x`` relative
    to ``c``, over the trapezoid window of half-width ``L / 2 + 3 win_blur + 2 + extra`` (re-centred each outer
    iteration). Returns the centres."""
    from scipy.optimize import least_squares
    from scipy.special import erf

    out = np.full(len(c0), np.nan)
    for i, (c, L) in enumerate(zip(c0, L0)):
        sg = blur
        ok = True
        for _ in range(outer):
            wb = (sg if win_blur is None else win_blur)
            h = L / 2 + 3 * wb + 2 + extra
            ci = int(round(c))
            hw = int(math.ceil(h + 1))
            if ci - hw < 0 or ci + hw >= prof.size:
                ok = False
                break
            idx = np.arange(ci - hw, ci + hw + 1)
            y = prof[idx]

            def model(q, idx=idx, sg=sg):
                B, A, cc, LL = q[:4]
                k = 4
                G = H = 0.0
                s_ = sg
                if ramp:
                    G = q[k]
                    k += 1
                if depth_ramp:
                    H = q[k]
                    k += 1
                if free_blur:
                    s_ = abs(q[k])
                    k += 1
                x = idx - cc
                r2 = max(s_, 0.3) * math.sqrt(2)
                m = 0.5 * (erf((x + LL / 2) / r2) - erf((x - LL / 2) / r2))
                return B + G * x - (A + H * x) * m

            wgt = np.clip(h + 0.5 - np.abs(idx - c), 0, 1)
            q0 = [np.max(y), np.ptp(y), c, L] + ([0.0] if ramp else []) + ([0.0] if depth_ramp else []) + (
                [sg] if free_blur else [])
            res = least_squares(lambda q, y=y, wgt=wgt: (model(q) - y) * wgt, q0, method="lm")
            q = res.x
            if not (abs(q[2] - c) < 0.5 * L and q[1] > 0):
                ok = False
                break
            c, L = q[2], q[3]
            if free_blur:
                sg = min(max(abs(q[-1]), 0.5), 6.0)
        out[i] = c if ok else np.nan
    return out


def relocalise(img, rec, variant, blur):
    """New arc positions of the markers of one tracked frame ``rec`` with ``variant``."""
    from mono_core.markers import subpixel_fit
    from mono_core.profile import line_profile

    line, chan, hw = rec["line"], rec["chan"], rec["hw"]
    s_m, L = rec["s"], rec["len"]
    step = 1.0
    method = variant
    across = 1.0
    if variant.startswith("super"):
        step, method = 0.5, variant.split(":")[1] if ":" in variant else "bilinear"
    if variant.startswith("hw"):  # another half width
        hw, method = int(variant[2]), "tracker"
        if variant[3:] == "c":  # cubic
            method = "cubic"
    if variant.startswith("across"):  # finer lines across (same half width in px)
        across, method = 0.5, "bilinear"
    fitopt = {}
    if variant.startswith("fit:"):  # dip-fit variants on the tracker's profile
        method = "tracker"
        for o in variant.split(":")[1].split("+"):
            if o == "ramp":
                fitopt["ramp"] = True
            elif o == "dramp":
                fitopt["depth_ramp"] = True
            elif o == "fblur":
                fitopt["free_blur"] = True
            elif o.startswith("wide"):
                fitopt["extra"] = float(o[4:] or 4)
            elif o.startswith("blur"):
                fitopt["blur"] = float(o[4:])
            elif o == "py":
                pass
    s0 = math.floor(s_m.min() - L.max() - 20)
    s1 = math.ceil(s_m.max() + L.max() + 20)
    s = np.arange(s0, s1 + 1e-9, step)
    t = np.arange(-hw, hw + 1e-9, across)
    if variant.startswith("wl"):  # data-driven line weights: lines -N-e..N+e, weight gain / residual variance
        ext = int(variant[2]) if len(variant) > 2 and variant[2].isdigit() else 0
        tt = np.arange(-hw - ext, hw + ext + 1, dtype=np.float64)
        from mono_core.profile import sample_strip
        strip = sample_strip(img, chan.index, line, s, tt, invert=chan.invert)
        if not np.isfinite(strip).all():
            return np.full(s_m.shape, np.nan)
        K = tt.size
        ref = strip[K // 2 - 1: K // 2 + 2].mean(axis=0)
        rz = ref - ref.mean()
        w = np.empty(K)
        for k in range(K):
            y = strip[k] - strip[k].mean()
            b = (rz @ y) / (rz @ rz)
            v = np.mean((y - b * rz) ** 2)
            w[k] = max(b, 0.0) / max(v, 1e-6)
        if "s" in variant[2:]:  # symmetric across (odd structure - ragged ends - cancels)
            w = np.minimum(w, w[::-1])
        if "u" in variant[2:]:  # uniform weights over the chosen lines (only the line selection)
            w = (w >= 0.5 * w.max()).astype(float)
        prof = (w[:, None] * strip).sum(axis=0) / w.sum()
        start = (s_m - s[0]) / step
        c, depth, unit, lengths = subpixel_fit(prof, start, length_px=L, blur_px=blur, iterations=4)
        rec.setdefault("w", []).append(w / w.max())
        return s[0] + c
    if variant.startswith("fade"):  # lines fade in with their distance inside the thread edges (width / 2 - |t|)
        from mono_core.profile import sample_strip
        lo = {"fadeA": 1.1, "fadeB": 1.6}[variant]
        half = 0.5 * rec["width"]
        kmax = int(math.floor(half - lo)) + 1
        tt = np.arange(-kmax, kmax + 1, dtype=np.float64)
        w = np.clip(half - np.abs(tt) - lo, 0.0, 1.0)
        if w.sum() <= 0:
            tt, w = np.zeros(1), np.ones(1)
        strip = sample_strip(img, chan.index, line, s, tt, invert=chan.invert)
        prof = (w[:, None] * strip).sum(axis=0) / w.sum()
        start = (s_m - s[0]) / step
        c, depth, unit, lengths = subpixel_fit(prof, start, length_px=L, blur_px=blur, iterations=4)
        return s[0] + c
    if variant.startswith("tw") or variant.startswith("core"):  # tapered / denser line sets
        from mono_core.profile import sample_strip
        if variant.startswith("core"):  # lines every 0.5 px within +-(hw - 0.5)
            tt = np.arange(-(hw - 0.5), hw - 0.5 + 1e-9, 0.5)
            w = np.ones(tt.size)
        else:  # lines -hw..hw, the outer pair at weight tw<x>
            tt = np.arange(-hw, hw + 1, dtype=np.float64)
            w = np.ones(tt.size)
            w[0] = w[-1] = float(variant[2:])
        strip = sample_strip(img, chan.index, line, s, tt, invert=chan.invert)
        prof = (w[:, None] * strip).sum(axis=0) / w.sum()
        start = (s_m - s[0]) / step
        c, depth, unit, lengths = subpixel_fit(prof, start, length_px=L, blur_px=blur, iterations=4)
        return s[0] + c
    if variant.startswith("cside"):  # one tissue regressor per side: the mean of the lines beyond the edge
        from mono_core.profile import sample_strip
        d0 = float(variant[5:] or 2)
        r = 0.5 * rec["width"]
        offs = r + d0 + np.arange(3.0)
        tt = np.concatenate([np.arange(-hw, hw + 1, dtype=np.float64), -offs, offs])
        strip = sample_strip(img, chan.index, line, s, tt, invert=chan.invert)
        if not np.isfinite(strip).all():
            return np.full(s_m.shape, np.nan)
        K = 2 * hw + 1
        prof = strip[:K].mean(axis=0)
        Q = np.stack([strip[K:K + 3].mean(axis=0), strip[K + 3:].mean(axis=0)])
        keep = np.ones(s.size, dtype=bool)
        for sk, lk in zip(s_m, L):
            keep &= np.abs(s - sk) > lk / 2 + 4
        Qc = Q - Q[:, keep].mean(axis=1, keepdims=True)
        pc = prof - prof[keep].mean()
        beta, *_ = np.linalg.lstsq(Qc[:, keep].T, pc[keep], rcond=None)
        rec.setdefault("beta", []).append(beta)
        prof = prof - beta @ Qc
        start = (s_m - s[0]) / step
        c, depth, unit, lengths = subpixel_fit(prof, start, length_px=L, blur_px=blur, iterations=4)
        return s[0] + c
    if variant.startswith("clut"):  # regress out the tissue seen beside the thread (lines outside it)
        from mono_core.profile import sample_strip
        kmax = int(variant[4:] or 6)
        r = 0.5 * rec["width"]
        t_out = np.concatenate([-(r + np.arange(1, kmax + 1)), r + np.arange(1, kmax + 1)])
        tt = np.concatenate([np.arange(-hw, hw + 1, dtype=np.float64), t_out])
        strip = sample_strip(img, chan.index, line, s, tt, invert=chan.invert)
        if not np.isfinite(strip).all():
            return np.full(s_m.shape, np.nan)
        prof = strip[: 2 * hw + 1].mean(axis=0)
        Q = strip[2 * hw + 1:]
        keep = np.ones(s.size, dtype=bool)
        for sk, lk in zip(s_m, L):
            keep &= np.abs(s - sk) > lk / 2 + 4
        Qc = Q - Q[:, keep].mean(axis=1, keepdims=True)
        pc = prof - prof[keep].mean()
        beta, *_ = np.linalg.lstsq(Qc[:, keep].T, pc[keep], rcond=None)
        prof = prof - beta @ Qc
        start = (s_m - s[0]) / step
        c, depth, unit, lengths = subpixel_fit(prof, start, length_px=L, blur_px=blur, iterations=4)
        return s[0] + c
    if method == "cubic" and variant.startswith("hw"):
        t = np.arange(-hw, hw + 1e-9, across)
    if method == "tracker":
        prof = line_profile(img, chan.index, line, s, half_width=hw, invert=chan.invert)
    elif method == "spline":
        prof = spline_profile(rec["coef"], line, s, t)
    else:
        prof = sample_profile(rec["plane"], line, s, t, method)
    start = (s_m - s[0]) / step
    if variant.startswith("fit:"):
        return s[0] + dip_fit_py(prof, start, L, **fitopt)
    c, depth, unit, lengths = subpixel_fit(prof, start, length_px=L / step, blur_px=blur / step, iterations=4)
    return s[0] + c * step


FLAT_TISSUE = dict(texture_low=0.0, texture_mid=0.0, vessels=0, crossing_vessels=0, blood=0, spots=0)


def ablated(name, scale, frames):
    """``name`` = ``base@key=value;...`` (``flat``: a uniform tissue): the base scenario with its look changed."""
    from service.synthetic.evaluate import make_scenario
    from service.synthetic.look import Look

    base, _, spec = name.partition("@")
    sc0, jpeg_q = scenario(base, scale, frames)
    look = sc0.look if sc0.look is not None else Look.default()
    kw = {}
    for item in spec.split(";"):
        if item == "flat":
            kw.update({k: (type(getattr(look, k))(v) if getattr(look, k) is not None else v)
                       for k, v in FLAT_TISSUE.items()})
        elif item:
            k, v = item.split("=")
            cur = getattr(look, k)
            kw[k] = type(cur)(float(v)) if cur is not None else (int(v) if v.isdigit() else float(v))
    look = look.replace(**kw)
    if base.startswith("random"):
        return make_scenario("random", seed=int(base[6:] or 0), n_frames=frames, scale=scale, look=look), jpeg_q
    return make_scenario(base if base != "default" else "oblique", n_frames=frames, scale=scale, look=look), jpeg_q


def collect(name, scale, frames, cache, variants):
    from mono_core.tracker import SutureTracker, TrackerConfig

    sc, jpeg_q = ablated(name, scale, frames) if "@" in name else scenario(name, scale, frames)
    cfg = TrackerConfig()
    views = ("left", "right")
    trk = {v: SutureTracker(cfg) for v in views}
    n = sc.spec.n_markers
    nf = sc.n_frames
    E = {v: {k: np.full((nf, n), np.nan) for k in ["obs"] + variants} for v in views}
    S = {v: np.full((nf, n), np.nan) for v in views}
    X = {v: np.full((nf, n, 2), np.nan) for v in views}  # true image centre (phase)
    ACR = {v: np.full((nf, n), np.nan) for v in views}  # line offset across vs truth
    ANG = {v: np.full(nf, np.nan) for v in views}
    TILT = np.full(nf, np.nan)
    HW = {v: np.full(nf, np.nan) for v in views}
    LEN = {v: np.full((nf, n), np.nan) for v in views}
    for i, pair in enumerate(frames_of(name, sc, jpeg_q, scale, cache)):
        truth = dict(zip(views, band_centres_px(sc, i)))
        # out-of-plane angle of the thread (left camera): from the first and last marker
        um = np.asarray(sc.spec.u_markers_mm, dtype=np.float64)
        P = sc.material_points_mm(i, um[[0, -1]])
        dvec = P[1] - P[0]
        TILT[i] = math.degrees(math.asin(abs(dvec[2]) / np.linalg.norm(dvec)))
        for v, img in zip(views, pair):
            o = trk[v].update(img)
            if o.status != "ok":
                continue
            tr = trk[v]._track
            ids = o.marker_ids
            line = tr.fit.line
            u = o.direction_px
            q = truth[v][ids]
            E[v]["obs"][i, ids] = (o.markers_px - q) @ u
            S[v][i, ids] = (q - truth[v][0]) @ u
            X[v][i, ids] = q
            nrm = line.normal
            s_m = tr.s_markers[ids]
            ACR[v][i, ids] = (q - line.points(s_m)) @ nrm
            ANG[v][i] = math.degrees(math.atan2(u[1], u[0]))
            HW[v][i] = tr.half_width
            LEN[v][i, ids] = tr.lengths[ids]
            rec = dict(line=line, chan=tr.chan, hw=tr.half_width, s=s_m, len=tr.lengths[ids], width=tr.fit.width_px)
            if variants:
                rec["plane"] = _channel_plane(np.asarray(img), tr.chan)
                if "spline" in variants:
                    from scipy.ndimage import spline_filter
                    rec["coef"] = spline_filter(rec["plane"].astype(np.float64), order=3)
            for var in variants:
                s_new = relocalise(np.asarray(img), rec, var, cfg.template_blur_px)
                E[v][var][i, ids] = (line.points(s_new) - q) @ u
    return dict(E=E, S=S, X=X, ACR=ACR, ANG=ANG, TILT=TILT, HW=HW, LEN=LEN, look=sc.look)


def pixel_locking(quantize: bool = True) -> None:
    """Synthetic, noise-free: an analytic blurred thread with one band (the renderer's closed form), its profile
    sampled as the tracker samples it (bilinear, lines -1..1) and the dip fit, over 10 sub-pixel phases of the
    band's position; prints the bias's mean and peak-to-peak (px) per blur and angle."""
    from scipy.special import ndtr

    from mono_core.markers import subpixel_fit
    from mono_core.profile import Centreline, line_profile

    L = 22.3
    for sig in (0.7, 1.0, 1.4):
        for ang_deg in (0, 10, 30, 45):
            ang = math.radians(ang_deg)
            u = np.array([math.cos(ang), math.sin(ang)])
            n = np.array([-u[1], u[0]])
            errs = []
            for ph in np.linspace(0, 1, 11)[:-1]:
                cx, cy = 60 + ph * u[0], 40 + ph * u[1]
                yy, xx = np.mgrid[0:80, 0:120].astype(float)
                a = (xx - cx) * u[0] + (yy - cy) * u[1]
                d = (xx - cx) * n[0] + (yy - cy) * n[1]
                sg = math.sqrt(sig ** 2 + 1 / 12)
                img = 60 + (ndtr((d + 3.5) / sg) - ndtr((d - 3.5) / sg)) * (
                    200 - 150 * (ndtr((a + L / 2) / sg) - ndtr((a - L / 2) / sg)))
                if quantize:
                    img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
                line = Centreline(np.array([60.0, 40.0]), u, np.zeros(3))
                s = np.arange(-35, 36, dtype=float)
                prof = line_profile(img, 0, line, s, half_width=1)
                c, *_ = subpixel_fit(prof, np.array([35.0 + ph]), length_px=L, blur_px=1.0, iterations=5)
                errs.append(c[0] + s[0] - ph)
            errs = np.array(errs)
            print(f"blur {sig} px, {ang_deg:2d} deg, {'8-bit' if quantize else 'float'}: bias mean "
                  f"{errs.mean():+.4f}, peak to peak {np.ptp(errs):.4f} px")


def regress(e, feats):
    """R^2 of the slow error ``e`` (T, N) (per-marker const removed, frame mean removed) on features
    (T, N, F); returns (r2, rms before, rms after)."""
    m = np.isfinite(e) & np.isfinite(feats).all(axis=-1)
    y = e[m]
    Xf = feats[m]
    Xf = np.column_stack([Xf, np.ones(len(y))])
    beta, *_ = np.linalg.lstsq(Xf, y, rcond=None)
    r = y - Xf @ beta
    return 1 - r.var() / y.var(), float(np.sqrt(np.mean(y ** 2))), float(np.sqrt(np.mean(r ** 2))), beta


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="random0,random1,random2,defocus")
    ap.add_argument("--scale", type=float, default=1.0)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--cache", default="/tmp/prec_cache")
    ap.add_argument("--variants", default="tracker,bilinear,cubic,lanczos,spline,super:bilinear,super:cubic")
    ap.add_argument("--pixel-locking", action="store_true", help="only the synthetic pixel-locking check")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    if args.pixel_locking:
        pixel_locking(True)
        pixel_locking(False)
        return 0
    variants = [v for v in args.variants.split(",") if v]
    for name in args.only.split(","):
        r = collect(name, args.scale, args.frames, args.cache, variants)
        print(f"== {name}: {r['look'].describe() if r['look'] is not None else 'default look'}")
        for v in ("left", "right"):
            sl = slice(10, None)
            line = []
            for k in ["obs"] + variants:
                d = decompose(r["E"][v][k][sl], r["S"][v][sl], np.ones_like(r["S"][v][sl]), 9)
                line.append(f"{k} {d['const']:.3f}/{d['drift']:.3f}/{d['jitter']:.3f}")
            print(f"  {v}: " + "  ".join(line))
            # causes of the tracker's slow error
            e = r["E"][v]["obs"][sl]
            ec = e - np.nanmean(e, axis=1, keepdims=True)
            ec = ec - np.nanmean(ec, axis=0, keepdims=True)
            es = smooth(ec, 9)
            X = r["X"][v][sl]
            ph = 2 * math.pi * X
            f_phase = np.stack([np.cos(ph[..., 0]), np.sin(ph[..., 0]), np.cos(ph[..., 1]), np.sin(ph[..., 1])], -1)
            T, N = e.shape
            ang = np.broadcast_to(r["ANG"][v][sl][:, None], (T, N))
            tilt = np.broadcast_to(r["TILT"][sl][:, None], (T, N))
            mk = np.broadcast_to(np.arange(N)[None, :], (T, N)).astype(float)
            acr = r["ACR"][v][sl]
            ln = r["LEN"][v][sl]
            hwv = np.broadcast_to(r["HW"][v][sl][:, None], (T, N))
            for label, ee in (("raw", ec), ("slow", es)):
                out = []
                for fname, F in (("phase", f_phase),
                                 ("angle*mk", np.stack([ang * mk, ang], -1)),
                                 ("tilt*mk", np.stack([tilt * mk, tilt, tilt ** 2 * mk], -1)),
                                 ("across", np.stack([acr, acr * mk], -1)),
                                 ("length", np.stack([ln, ln * mk], -1)),
                                 ("halfwidth", np.stack([hwv, hwv * mk], -1))):
                    r2, b, a, _ = regress(ee, F)
                    out.append(f"{fname} R2 {r2:.2f}")
                print(f"    {label} rms {np.sqrt(np.nanmean(ee ** 2)):.3f}: " + ", ".join(out))
            print(f"    half width {np.unique(r['HW'][v][sl][np.isfinite(r['HW'][v][sl])])}, across offset rms "
                  f"{np.sqrt(np.nanmean(acr ** 2)):.3f} px, tilt {np.nanmin(r['TILT']):.0f}-{np.nanmax(r['TILT']):.0f}"
                  f" deg, lengths {np.nanmin(ln):.1f}-{np.nanmax(ln):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
