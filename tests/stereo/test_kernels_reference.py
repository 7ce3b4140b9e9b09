"""The compiled stereo kernels (``stereo._kernels``) against their plain-numpy references (``stereo._reference``),
on the inputs the estimator really gives them: the production trackers and estimator on rendered frames (the
oblique preset at half size, one marker hidden in the right view for a few frames, then back), every kernel call
recorded with its inputs and outputs. The kernels the estimator only calls from inside other kernels (the line
Jacobian, the update, the Gauss-Newton loop, the whitening, ...) are compared on the recorded solutions' states.

Tolerances: the references sum in another order and solve instead of inverting (``lstsq``, Cholesky, ``solve``),
so results agree to rounding: ``RTOL`` relative (1e-9 of a 60 mm depth is 6e-8 um) on well-conditioned
quantities; the Gauss-Newton loop's results, which go through a few steps of an ill-conditioned 3D line (the depth
along the view direction), to ``GN_TOL`` (1e-7 mm / rad: 1e-4 um, five orders below the 0.01 mm precision).

``tests/test_kernels_without_jit.py`` runs this module once more with ``NUMBA_DISABLE_JIT=1``: the kernels as the
Python they are written in (the lines a coverage tool then sees), checked against the same references.
"""

from __future__ import annotations

import os
import types

import numpy as np
import pytest

from mono_core.tracker import SutureTracker
from service.synthetic import Occluder, SyntheticRig, preset, render_frame
from stereo import _kernels, _reference, adjust, correspondence, estimator, geometry
from stereo.estimator import StereoStrainEstimator
from stereo.rig import Rig

RTOL, ATOL = 1e-9, 1e-12
GN_TOL = 1e-7
N_FRAMES = int(os.environ.get("SUTURE_KERNEL_REF_FRAMES", "12"))
HIDDEN = (6, 8)  # frames in which marker 2 is hidden in the right view

#: compiled kernels the per-frame path calls directly (recorded); the others are nested in these
DIRECT = ("line_from_points", "line_summary", "line_shifted", "band_half_length", "band_points", "band_xy",
          "residual_rms_px", "whitened_chi2", "affine_gls", "marker_whitening", "prior_pairs_gate",
          "segment_lengths", "epipolar_px")


def _kernel_names() -> set[str]:
    return {n for n, f in vars(_kernels).items()
            if not n.startswith("_") and getattr(getattr(f, "py_func", f), "__module__", None) == _kernels.__name__}


def _close(a, b, rtol=RTOL, atol=ATOL, what=""):
    if isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b), what
        for k, (x, y) in enumerate(zip(a, b)):
            _close(x, y, rtol, atol, f"{what}[{k}]")
        return
    if isinstance(a, (bool, np.bool_)):
        assert bool(a) == bool(b), what
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, (what, a.shape, b.shape)
    if a.dtype.kind in "iub":
        np.testing.assert_array_equal(a, b, err_msg=what)
    else:
        np.testing.assert_allclose(a, b, rtol=rtol, atol=atol, err_msg=what)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """``{kernel name: [(args, result), ...]}`` of a run of the production trackers and estimator."""
    rig = SyntheticRig.endoscope(width_px=640, height_px=512, f_px=550.0)
    sc0 = preset("oblique", rig=rig, n_frames=N_FRAMES, seed=11)
    m = render_frame(sc0, HIDDEN[0]).truth.markers_px_right[2]
    occ = (Occluder(first_frame=HIDDEN[0], last_frame=HIDDEN[1], center_px=(float(m[0]), float(m[1])),
                    radius_px=9.0, views=("right",)),)
    sc = preset("oblique", rig=rig, n_frames=N_FRAMES, seed=11, occluders=occ)
    d = tmp_path_factory.mktemp("rig")
    sc.rig.write_cameramodels(d)
    calls: dict[str, list] = {name: [] for name in DIRECT}
    mp = pytest.MonkeyPatch()

    def recording(name, fn):
        def wrapped(*args):
            out = fn(*args)
            copy = tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args)
            calls[name].append((copy, out))
            return out
        return wrapped

    # the modules' `_k` replaced by a recording proxy (the kernels' own module is left alone: compiled kernels
    # resolve the kernels they call through its globals)
    proxy = types.SimpleNamespace(**{n: getattr(_kernels, n) for n in _kernel_names()})
    for name in DIRECT:
        setattr(proxy, name, recording(name, getattr(_kernels, name)))
    for mod in (estimator, correspondence, geometry, adjust):
        mp.setattr(mod, "_k", proxy)
    try:
        est = StereoStrainEstimator(Rig.load(d), tare_frames=3)
        tl, tr = SutureTracker(), SutureTracker()
        statuses = []
        for i in range(sc.n_frames):
            f = render_frame(sc, i)
            ol, orr = tl.update(f.left), tr.update(f.right)
            statuses.append((est.update(ol, orr, f.truth.t_s).status, len(orr.marker_ids)))
    finally:
        mp.undo()
    assert all(s in ("tare", "ok") for s, _ in statuses), statuses
    assert any(n < sc.spec.n_markers for _, n in statuses[HIDDEN[0]:HIDDEN[1] + 1]), statuses  # marker 2 dropped
    return calls


def test_every_kernel_has_a_reference():
    names = _kernel_names()
    assert len(names) >= 20
    assert names <= set(_reference.__all__), names - set(_reference.__all__)


@pytest.mark.parametrize("name", DIRECT)
def test_direct_kernel_matches_reference(recorded, name):
    calls = recorded[name]
    assert calls, f"{name} was never called on the rendered frames"
    for args, out in calls:
        ref = getattr(_reference, name)(*args)
        if name == "line_from_points":
            _close(out, ref, GN_TOL, GN_TOL, name)
        else:
            _close(out, ref, what=name)


def test_prior_pairs_gate_saw_a_gap(recorded):
    """The hidden marker: the previous frame's pairing applied with a marker missing in the right view."""
    gaps = [out for args, out in recorded["prior_pairs_gate"] if len(args[1]) < len(args[0])]
    assert gaps, "no frame with fewer right markers reached the prior pairing"


def test_nested_kernels_match_references_on_the_recorded_states(recorded):
    """The kernels called from inside others, on the states of the recorded line solutions."""
    lines = recorded["line_from_points"]
    assert len(lines) >= N_FRAMES - 2
    for args, out in lines:
        R, t, c_right, X_seed, xyl, xyr, Sl, Sr, n_iter, tol, relin = args
        P0, D, s, cov, gain = out[:5]
        _close(_kernels.basis(D), _reference.basis(D), what="basis")
        e1, e2 = _reference.basis(D)
        assert abs(e1 @ D) < 1e-12 and abs(e2 @ D) < 1e-12 and abs(e1 @ e2) < 1e-12
        _close(_kernels.predict(R, t, P0, D, s), _reference.predict(R, t, P0, D, s), what="predict")
        _close(_kernels.line_jacobian(R, t, P0, D, s), _reference.line_jacobian(R, t, P0, D, s), what="jacobian")
        step = gain.reshape(gain.shape[0], -1) @ np.full(gain.shape[1] * 4, 1e-4)
        _close(_kernels.apply_step(P0, D, s, step), _reference.apply_step(P0, D, s, step), what="apply_step")
        # the loop itself from a perturbed start (several steps, the gain re-linearised or kept)
        for relin_ in (relin, 0.0, 1e9):
            start = (P0 + 0.3 * _reference.basis(D)[0], D, s + 0.2)
            a = _kernels.adjust_line(R, t, *start, xyl, xyr, Sl, Sr, 5, tol, relin_)
            b = _reference.adjust_line(R, t, *start, xyl, xyr, Sl, Sr, 5, tol, relin_)
            _close(a, b, GN_TOL, GN_TOL, f"adjust_line relin={relin_}")
        _close(_kernels.planes_sin(P0, D, c_right), _reference.planes_sin(P0, D, c_right), what="planes_sin")
        X = out[6]
        _close(_kernels.segment_lengths(X), _reference.segment_lengths(X), what="segment_lengths")
    for args, _ in recorded["marker_whitening"]:
        dq, d, sig = args[:3]
        dd = np.ascontiguousarray(np.broadcast_to(d, (len(sig), 2)))
        sa, sp = np.hypot(sig, 0.05), np.hypot(sig + 0.1, 0.05)
        _close(_kernels.whitening(dq, dd, sa, sp), _reference.whitening(dq, dd, sa, sp), what="whitening")
        b = np.ascontiguousarray(dd * 1e-3)
        _close(_kernels.solve2(dq, b), _reference.solve2(dq, b), what="solve2")
    for args, _ in recorded["band_half_length"]:
        R, t, X, D, Jql = args[:5]
        _close(_kernels.image_scale(Jql, X, D), _reference.image_scale(Jql, X, D), what="image_scale")
    for args, _ in recorded["prior_pairs_gate"]:
        E, f_px, xyl, xyr = args[4:8]
        n = min(len(xyl), len(xyr))
        a, b = np.ascontiguousarray(xyl[:n]), np.ascontiguousarray(xyr[:n])
        _close(_kernels.epipolar_px(E, f_px, a, b), _reference.epipolar_px(E, f_px, a, b), what="epipolar_px")


def test_marker_whitening_and_band_half_length_branches(recorded):
    """The branches the run does not take: a fixed across-suture sigma, and no usable band length."""
    args, _ = recorded["marker_whitening"][0]
    dq, d, sig, floor, perp_floor, _, extra = args
    for perp_fixed in (-1.0, 0.4):
        _close(_kernels.marker_whitening(dq, d, sig, floor, perp_floor, perp_fixed, extra),
               _reference.marker_whitening(dq, d, sig, floor, perp_floor, perp_fixed, extra), what="marker_whitening")
    args, _ = recorded["band_half_length"][0]
    nan = np.full_like(args[6], np.nan)
    for ll, lr in ((nan, nan), (nan, args[7]), (np.zeros_like(args[6]), args[7])):
        a = _kernels.band_half_length(*args[:6], ll, lr)
        b = _reference.band_half_length(*args[:6], ll, lr)
        assert np.isnan(a[0]) == np.isnan(b[0])
        _close(a[1:], b[1:], what="band_half_length")
        if not np.isnan(a[0]):
            assert a[0] == pytest.approx(b[0], rel=RTOL)


def test_kernels_are_compiled_unless_jit_is_disabled():
    """What this module compares: compiled kernels, or (``NUMBA_DISABLE_JIT=1``) their Python."""
    assert hasattr(_kernels.line_from_points, "signatures") != (os.environ.get("NUMBA_DISABLE_JIT") == "1")
