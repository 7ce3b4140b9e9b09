"""Load (or, on a machine's first run, compile) the per-frame kernels before the first real frame.

The inner loops of ``mono_core`` and ``stereo`` are numba kernels, compiled on their first call for each
argument type and cached in ``__pycache__``. Without a warm-up that first call happens on the first frame
a service measures: 20-30 s on a fresh machine (the compilation), ~0.5 s with the cache (loading), during
which frames queue up and their capture -> publish latency is that long. :func:`warm_up` runs the trackers
and the stereo estimator on a few frames of a tiny rendered scene, in every image layout a source delivers
(colour, grey, and the strided halves of a side-by-side frame), and the lens undistortion of a mono camera
model, so that every signature the real frames need is ready. ``serve`` calls it before its first frame (once its
Zenoh session is open), ``measure`` for a live source (a camera, or ``--realtime``); a file that ``measure`` reads
at its own pace loads what its first frame needs on that frame (fewer signatures, no scene to render).

:func:`preload` starts the imports of the per-frame stack in a thread (numba, its CPU target's implementations,
which also import ``scipy.linalg``, the trackers, the estimator and mrcal: ~1.4 s of a start on the loaded 2-core
machine), so that they overlap with the opening of the source, whose decoder releases the GIL (the first frame of a
2560x1024 FFV1 video: ~0.8 s there); ``measure`` joins it before it builds the pipeline.
"""

from __future__ import annotations

import logging
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

_DONE = False


class Preload:
    """The thread of :func:`preload`; :meth:`join` waits for it and raises what it raised (an import error is the
    installation's, a traceback naming the module, as if the import had been made in the caller)."""

    def __init__(self, stereo: bool) -> None:
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(stereo,), name="suture-strain-preload", daemon=True)
        self._thread.start()

    def _run(self, stereo: bool) -> None:
        try:
            t0 = time.perf_counter()
            from numba.core.compiler_lock import global_compiler_lock
            from numba.core.registry import cpu_target

            # the implementations numba installs before it loads (or compiles) the first kernel; under its lock,
            # as numba itself does it, so a kernel called meanwhile waits instead of racing it
            with global_compiler_lock:
                cpu_target.target_context.refresh()
            import mono_core.tracker  # noqa: F401 - imported for the caller
            import service.pipeline  # noqa: F401
            if stereo:
                import stereo.estimator  # noqa: F401
            log.debug("per-frame modules imported in %.2f s (in the background)", time.perf_counter() - t0)
        except BaseException as exc:  # noqa: B036 - handed to join(), raised there
            self._error = exc

    def join(self) -> None:
        self._thread.join()
        if self._error is not None:
            err, self._error = self._error, None
            raise err


def preload(*, stereo: bool = True) -> Preload:
    """Import the per-frame stack in a thread (module docstring); call :meth:`Preload.join` before using it.

    The caller must not import those modules itself meanwhile (two threads importing one package graph can see
    each other's half-initialised modules), only work that releases the GIL (decoding a video, reading a file).
    """
    return Preload(stereo)


def warm_up(*, stereo: bool = True) -> float:
    """Run the tracking (and, with ``stereo``, the stereo) code paths once on synthetic frames.

    Idempotent (the second call returns at once). Returns the time it took (s). Nothing it computes is kept.
    """
    global _DONE
    if _DONE:
        return 0.0
    t0 = time.perf_counter()
    from mono_core.tracker import SutureTracker
    from service.synthetic import SyntheticRig, preset, render_frame

    rig = SyntheticRig.endoscope(width_px=320, height_px=256, f_px=350.0)
    sc = preset("oblique", rig=rig, n_frames=3, n_markers=4, spacing_mm=8.0, diameter_mm=0.6, seed=0)
    frames = [render_frame(sc, i) for i in range(sc.n_frames)]
    layouts = {
        "colour": [(f.left, f.right) for f in frames],
        "grey": [(np.ascontiguousarray(f.left[..., 1]), np.ascontiguousarray(f.right[..., 1])) for f in frames],
    }
    sbs = [np.concatenate([f.left, f.right], axis=1) for f in frames]
    w = frames[0].left.shape[1]
    layouts["side-by-side"] = [(img[:, :w], img[:, w:]) for img in sbs]
    est_rig = None
    with tempfile.TemporaryDirectory(prefix="suture_strain_warmup_") as d:
        sc.rig.write_cameramodels(d)
        if stereo:
            from stereo.rig import Rig

            est_rig = Rig.load(Path(d))
        else:  # mono with a camera model undistorts the markers (service.pipeline.MonoCamera)
            import mrcal

            from service.pipeline import MonoCamera

            MonoCamera(model=mrcal.cameramodel(str(Path(d) / "left.cameramodel"))).undistort_px(
                np.array([[100.0, 100.0], [200.0, 150.0]]))
    for name, pairs in layouts.items():
        tl, tr = SutureTracker(), SutureTracker()
        est = None
        if est_rig is not None:
            from stereo.estimator import StereoStrainEstimator

            est = StereoStrainEstimator(est_rig, tare_frames=1)
        for k, (a, b) in enumerate(pairs):
            ol, orr = tl.update(a), tr.update(b)
            if est is not None:
                est.update(ol, orr, k / sc.fps)
        log.debug("warm-up %s: last left status %s", name, ol.status)
    _DONE = True
    dt = time.perf_counter() - t0
    log.info("kernels ready in %.1f s", dt)
    return dt
