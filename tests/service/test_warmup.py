"""The kernel warm-up: after it, measuring real frames needs no further compilation (no new signature)."""

import numpy as np

from mono_core import _kernels as mono_kernels
from mono_core.tracker import SutureTracker
from service.synthetic import preset, render_frame
from service.warmup import warm_up
from stereo import _kernels as stereo_kernels
from stereo import lens as stereo_lens
from stereo.estimator import StereoStrainEstimator
from stereo.rig import Rig


def _signatures() -> dict[str, int]:
    out = {}
    for mod in (mono_kernels, stereo_kernels, stereo_lens):
        for name, obj in vars(mod).items():
            if hasattr(obj, "signatures"):
                out[f"{mod.__name__}.{name}"] = len(obj.signatures)
    return out


def test_after_warm_up_real_frames_need_no_compilation(tmp_path, monkeypatch):
    """Through the manifest (opt-in, ``use_manifest=True``): a fresh process writes it if absent."""
    import subprocess
    import sys

    from service import warmup

    subprocess.run([sys.executable, "-c", "from service.warmup import warm_up; warm_up(use_manifest=True)"],
                   check=True)
    monkeypatch.setattr(warmup, "_DONE", False)
    warm_up(use_manifest=True)
    assert warmup.last_method == "manifest"
    before = _signatures()
    assert before["mono_core._kernels.track_markers_fit"] >= 1 and before["mono_core._kernels.track_line"] >= 1
    assert before["stereo._kernels.line_from_points"] >= 1 and before["stereo._kernels.prior_pairs_gate"] >= 1
    assert before["stereo.lens.undistort"] >= 1
    assert warm_up() == 0.0  # idempotent
    # full-size frames, side-by-side halves and separate views, through the trackers and the estimator
    sc = preset("oblique", n_frames=6, seed=4)
    sc.rig.write_cameramodels(tmp_path)
    rig = Rig.load(tmp_path)
    for sbs in (True, False):
        tl, tr = SutureTracker(), SutureTracker()
        est = StereoStrainEstimator(rig, tare_frames=2)
        for i in range(sc.n_frames):
            f = render_frame(sc, i)
            if sbs:
                img = np.concatenate([f.left, f.right], axis=1)
                a, b = img[:, : f.left.shape[1]], img[:, f.left.shape[1]:]
            else:
                a, b = f.left, f.right
            m = est.update(tl.update(a), tr.update(b), f.truth.t_s)
        assert m.status == "ok", m.reason
    after = _signatures()
    assert {k: (before[k], after[k]) for k in after if after[k] != before[k]} == {}


def test_preload_imports_in_a_thread_and_join_raises_its_error(monkeypatch):
    """``measure``'s background import of the per-frame stack: join() waits, and an import error is raised there
    (a broken installation is a traceback naming the module, not a silent fallback)."""
    import sys

    import pytest

    from service import warmup

    warmup.preload(stereo=True).join()
    assert "stereo.estimator" in sys.modules and "mono_core.tracker" in sys.modules
    monkeypatch.setitem(sys.modules, "numba.core.registry", None)  # importing it now raises ImportError
    p = warmup.preload(stereo=False)
    with pytest.raises(ImportError, match="numba.core.registry"):
        p.join()
    p.join()  # raised once


def test_a_manifest_of_other_sources_or_none_is_not_used(tmp_path, monkeypatch):
    from service import warmup

    monkeypatch.setattr(warmup, "_manifest_path", lambda mode: tmp_path / f"m-{mode}.pkl")
    assert warmup._load_manifest("stereo") == "no manifest yet"
    (tmp_path / "m-stereo.pkl").write_bytes(b"not a pickle")
    assert warmup._load_manifest("stereo").startswith("the manifest cannot be read")
    from mono_core.spline import NaturalCubicSpline

    NaturalCubicSpline([0.0, 1.0, 2.0], [0.0, 1.0, 0.0])  # at least one kernel signature in this process
    warmup._save_manifest("stereo")  # the signatures of this process
    assert warmup._load_manifest("stereo") is None
    stamp = warmup._stamp()
    monkeypatch.setattr(warmup, "_stamp", lambda: stamp[:-1] + ((("mono_core/x.py", 1, 2),),))  # a source changed
    assert warmup._load_manifest("stereo") == "the manifest is of other sources, numba or Python"
