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
The scene runs once per change of the sources (or numba, Python): :func:`warm_up` then records the signatures in
a manifest next to this file (``__pycache__``), and later warm-ups load those signatures directly: no scene
to render, no frames to run.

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


def warm_up(*, stereo: bool = True, use_manifest: bool = False) -> float:
    """Make every kernel signature the frames need ready: loaded from numba's cache (or compiled).

    With a manifest of the signatures a previous warm-up needed (same sources, numba and Python), each is loaded
    (or compiled) directly: no scene to render and run. Otherwise (or with ``use_manifest`` false) the tracking
    (and, with ``stereo``, the stereo) code paths run once on synthetic frames, and the manifest is written.
    Idempotent (the second call returns at once). Returns the time it took (s). Nothing it computes is kept;
    :data:`last_method` says which way it went (``"manifest"`` or ``"scene"``).

    The manifest is opt-in (``use_manifest=True``), not the default: a manifest recorded in one test process on
    main (2026-12-22) lacked 30 of the signatures a later ``serve --preview-hz`` needed (``refine_fast``,
    ``strip_samples``, ``dip_fit``, ...), so they compiled on live frames and the browser view's publish -> shown
    p95 went from 50 to 136-195 ms (``test_view_browser``). Until a manifest is checked complete, every warm-up runs
    the scene.
    """
    global _DONE, last_method
    if _DONE:
        return 0.0
    t0 = time.perf_counter()
    mode = "stereo" if stereo else "mono"
    why = _load_manifest(mode) if use_manifest else "not asked to use the manifest"
    if why is None:
        last_method = "manifest"
    else:
        log.debug("warm-up on a rendered scene: %s", why)
        # recorded only from a process that had loaded no kernel before: then the manifest holds exactly what the
        # scene needed (a test process's other signatures would make every later warm-up load them too)
        clean = not any(d.signatures for _, _, d in _dispatchers())
        _run_scene(stereo)
        if clean:
            _save_manifest(mode)
        last_method = "scene"
    _DONE = True
    dt = time.perf_counter() - t0
    log.info("kernels ready in %.1f s (%s)", dt, last_method)
    return dt


def _run_scene(stereo: bool) -> None:
    """The trackers (and the estimator) on a tiny rendered scene in every image layout."""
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


#: Which way the last :func:`warm_up` went: ``"manifest"``, ``"scene"``, or None (none yet).
last_method: str | None = None

#: The modules whose compiled kernels the frames call (their dispatchers are recorded in the manifest).
_KERNEL_PACKAGES = ("mono_core", "stereo")
_MANIFEST_VERSION = 1


def _manifest_path(mode: str) -> Path:
    return Path(__file__).resolve().parent / "__pycache__" / f"warmup-signatures-{mode}.pkl"


def _stamp() -> tuple:
    """What the recorded signatures depend on: numba, Python and the per-frame sources (path, mtime, size)."""
    import sys

    import numba

    root = Path(__file__).resolve().parent.parent
    files = [p for pkg in _KERNEL_PACKAGES for p in sorted((root / pkg).glob("*.py"))]
    files += [root / "service" / "warmup.py", root / "service" / "pipeline.py"]
    return (_MANIFEST_VERSION, numba.__version__, sys.version,
            tuple((str(p.relative_to(root)), p.stat().st_mtime_ns, p.stat().st_size) for p in files))


def _dispatchers():
    """``(module name, name, dispatcher)`` of every compiled kernel of the per-frame packages imported now."""
    import sys

    from numba.core.dispatcher import Dispatcher

    for mod_name, mod in sorted(sys.modules.items()):
        if mod is None or mod_name.split(".")[0] not in _KERNEL_PACKAGES:
            continue
        for name, obj in sorted(vars(mod).items()):
            if isinstance(obj, Dispatcher) and getattr(obj, "__module__", mod_name) == mod_name:
                yield mod_name, name, obj


def _save_manifest(mode: str) -> None:
    """Record the signatures of every kernel now compiled or loaded (after the scene: those frames need)."""
    import pickle

    entries = [(m, n, sig) for m, n, d in _dispatchers() for sig in d.signatures]
    path = _manifest_path(mode)
    try:
        path.parent.mkdir(exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_bytes(pickle.dumps({"stamp": _stamp(), "entries": entries}))
        tmp.replace(path)
    except OSError as exc:  # a read-only installation: the next warm-up renders the scene again
        log.debug("warm-up manifest not written (%s): %s", path, exc)


def _load_manifest(mode: str) -> str | None:
    """Load (or compile) every signature of the manifest; None when done, else why it could not be used."""
    import importlib
    import pickle

    path = _manifest_path(mode)
    try:
        data = pickle.loads(path.read_bytes())  # our own cache directory, like numba's cache files
        if data.get("stamp") != _stamp():
            return "the manifest is of other sources, numba or Python"
        entries = data["entries"]
    except FileNotFoundError:
        return "no manifest yet"
    except Exception as exc:  # an unreadable manifest is a reason to render the scene
        return f"the manifest cannot be read: {exc}"
    if not entries:
        return "the manifest is empty"
    for mod_name, name, sig in entries:
        disp = getattr(importlib.import_module(mod_name), name)  # an import error propagates
        disp.compile(sig)  # from the cache: a load (compiled, and cached, when the cache lacks it)
    log.debug("warm-up: %d kernel signatures from the manifest", len(entries))
    return None
