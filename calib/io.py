"""Files of the calibration workflow: corners cache (vnl), OpenCV stereo import, atomic rig output.

Directions (``docs/conventions.md``): OpenCV's ``stereoCalibrate`` ``R, T`` map a point from the
left camera frame into the right camera frame, ``p_right = R @ p_left + T``; that is exactly
``T_right_left``, which mrcal stores as the right model's ``rt_cam_ref`` (reference = left).
"""

from __future__ import annotations

import fnmatch
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import mrcal
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

logger = logging.getLogger(__name__)

_OPENCV_LENSMODELS = {4: "LENSMODEL_OPENCV4", 5: "LENSMODEL_OPENCV5", 8: "LENSMODEL_OPENCV8", 12: "LENSMODEL_OPENCV12"}


# --------------------------------------------------------------------------------------------- cache
def read_corners_cache(path: str | os.PathLike, *, board: tuple[int, int]) -> dict[str, NDArray[np.float64] | None]:
    """Read an mrcal corners cache (``filename x y [weight|level]``; ``filename - -`` = no board).

    Parameters
    ----------
    path : path
        The ``.vnl`` file. A header ``# filename x y weight`` (or ``level``, mrcal's default, where
        weight = 0.5**level and ``-`` marks an outlier) names the 4th column; without a header a
        4th column is read as a weight.
    board : (cols, rows)
        Inner corners per row and column; every detected image must have ``cols * rows`` rows.

    Returns
    -------
    dict
        Filename -> ``(rows, cols, 3)`` float64 ``(x, y, weight)`` px, or None for "no board", in
        file order.

    Raises
    ------
    InputError
        Unreadable file, malformed line, a wrong corner count for an image.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"--corners-cache: cannot read {str(p)!r}: {e}") from e
    cols, rows = board
    kind = "weight"
    per_file: dict[str, list[tuple[float, float, float]] | None] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            fields = s.lstrip("#").split()
            if len(fields) >= 4 and fields[:3] == ["filename", "x", "y"]:
                kind = fields[3]
                if kind not in ("weight", "level"):
                    raise InputError(f"--corners-cache {str(p)!r} line {lineno}: unknown 4th column {kind!r}")
            continue
        f = s.split()
        if len(f) not in (3, 4):
            raise InputError(f"--corners-cache {str(p)!r} line {lineno}: expected 'filename x y [weight]', got {s!r}")
        name = f[0]
        if f[1] == "-" and f[2] == "-":
            if per_file.get(name):
                raise InputError(f"--corners-cache {str(p)!r} line {lineno}: {name!r} has corners and '- -'")
            per_file[name] = None
            continue
        try:
            x, y = float(f[1]), float(f[2])
            if len(f) == 3:
                w = 1.0
            elif f[3] == "-":
                w = -1.0
            elif kind == "level":
                w = 0.5 ** float(f[3])
            else:
                w = float(f[3])
        except ValueError as e:
            raise InputError(f"--corners-cache {str(p)!r} line {lineno}: not a number in {s!r}") from e
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(w)):
            raise InputError(f"--corners-cache {str(p)!r} line {lineno}: non-finite value in {s!r}")
        lst = per_file.setdefault(name, [])
        if lst is None:
            raise InputError(f"--corners-cache {str(p)!r} line {lineno}: {name!r} has '- -' and corners")
        lst.append((x, y, w))
    if not per_file:
        raise InputError(f"--corners-cache: {str(p)!r} holds no detections")
    out: dict[str, NDArray[np.float64] | None] = {}
    for name, lst in per_file.items():
        if lst is None:
            out[name] = None
            continue
        if len(lst) != cols * rows:
            raise InputError(
                f"--corners-cache {str(p)!r}: {name!r} has {len(lst)} corners, the board "
                f"{cols}x{rows} has {cols * rows} (board size mismatch?)"
            )
        out[name] = np.array(lst, dtype=np.float64).reshape(rows, cols, 3)
    return out


def write_corners_cache(path: str | os.PathLike, detections: Sequence[tuple[str, NDArray | None]]) -> None:
    """Write detections as an mrcal corners cache with a weight column.

    Parameters
    ----------
    path : path
        Output ``.vnl``.
    detections : sequence of (filename, corners or None)
        ``corners`` is ``(rows, cols, 2)`` px or ``(rows, cols, 3)`` with weights; None writes
        ``filename - -``.
    """
    lines = ["# filename x y weight"]
    for name, c in detections:
        if " " in name:
            raise InputError(f"corners cache: file name {name!r} contains a space")
        if c is None:
            lines.append(f"{name} - - -")
            continue
        c = np.asarray(c, dtype=np.float64)
        flat = c.reshape(-1, c.shape[-1])
        for row in flat:
            w = row[2] if flat.shape[1] > 2 else 1.0
            lines.append(f"{name} {row[0]:.6f} {row[1]:.6f} {w:.6g}")
    Path(path).write_text("\n".join(lines) + "\n")


def select_names(names: Sequence[str], pattern: str) -> list[str]:
    """Names (from a corners cache) matching a glob, by full name or by basename, sorted."""
    return sorted(n for n in names if fnmatch.fnmatch(n, pattern) or fnmatch.fnmatch(os.path.basename(n), os.path.basename(pattern)))


# ---------------------------------------------------------------------------------------- OpenCV import
#: the smallest baseline accepted, mm: a T in metres (an endoscope's 4-6 mm -> 0.004-0.006) or in cm is refused
MIN_BASELINE_MM = 0.1


def _read_mat(fs: cv2.FileStorage, names: Sequence[str], path: Path) -> NDArray[np.float64] | None:
    for n in names:
        node = fs.getNode(n)
        if not node.empty():
            try:
                m = node.mat()
            except (cv2.error, SystemError) as e:  # a malformed matrix node
                raise InputError(f"--import-opencv: {str(path)!r}: field {n!r} is not a valid matrix "
                                 f"({str(e).strip().splitlines()[-1]})") from e
            if m is not None:
                m = np.asarray(m, dtype=np.float64)
                if not np.all(np.isfinite(m)):
                    raise InputError(f"--import-opencv: {str(path)!r}: field {n!r} has non-finite values")
                return m
    return None


def check_baseline_units(baseline_mm: float, *, source: str) -> None:
    """Refuse a zero baseline or one so small that the lengths cannot be millimetres.

    Raises
    ------
    InputError
        Naming ``source`` and the baseline, saying which unit is expected.
    """
    if not (np.isfinite(baseline_mm) and baseline_mm > 0):
        raise InputError(f"{source}: zero baseline (T = 0: both cameras at one place); T must be the translation "
                         "between the cameras in millimetres")
    if baseline_mm < MIN_BASELINE_MM:
        raise InputError(
            f"{source}: baseline {baseline_mm:.4g} mm is below {MIN_BASELINE_MM} mm: lengths must be in "
            f"millimetres (a T in metres gives 1000x too small a baseline: {1000 * baseline_mm:.4g} mm if so; "
            "recalibrate with the square size in mm or scale T)"
        )


def read_opencv_stereo(
    paths: Sequence[str | os.PathLike], *, imagersize: tuple[int, int] | None = None
) -> dict:
    """Read an OpenCV stereo calibration (``K1 D1 K2 D2 R T``; ``M1``/``M2`` accepted for ``K``).

    Parameters
    ----------
    paths : sequence of path
        One or more ``.yml``/``.yaml``/``.xml`` files (OpenCV's sample writes intrinsics and
        extrinsics to two files); later files do not override earlier ones.
    imagersize : (W, H) or None
        Required unless the file has ``imageSize`` or ``image_width``/``image_height``.

    Returns
    -------
    dict
        ``K1, D1, K2, D2`` (3x3, (n,)), ``R`` (3, 3), ``T`` (3,), ``imagersize`` (W, H). ``R, T`` map
        left-camera points into the right camera frame: ``p_right = R @ p_left + T``.

    Raises
    ------
    InputError
        A missing file or field, bad shapes, an unsupported distortion length.
    """
    found: dict[str, NDArray | None] = {}
    origin: dict[str, str] = {}
    size = None
    for path in paths:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"--import-opencv: no such file {str(p)!r}")
        try:
            fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as e:  # OpenCV 5 raises SystemError on a parse error
            cause = e.__cause__ if isinstance(e, SystemError) and e.__cause__ is not None else e
            raise InputError(f"--import-opencv: cannot parse {str(p)!r} as OpenCV YAML/XML: "
                             f"{str(cause).strip().splitlines()[-1] if str(cause).strip() else 'malformed'}") from e
        if not fs.isOpened():
            raise InputError(f"--import-opencv: cannot parse {str(p)!r} as OpenCV YAML/XML")
        try:
            for key, names in (("K1", ("K1", "M1", "cameraMatrix1")), ("D1", ("D1", "distCoeffs1")),
                               ("K2", ("K2", "M2", "cameraMatrix2")), ("D2", ("D2", "distCoeffs2")),
                               ("R", ("R",)), ("T", ("T",))):
                if found.get(key) is None:
                    found[key] = _read_mat(fs, names, p)
                    if found[key] is not None:
                        origin[key] = str(p)
            if size is None:
                s = _read_mat(fs, ("imageSize", "image_size"), p)
                if s is not None and s.size == 2:
                    size = (int(s.ravel()[0]), int(s.ravel()[1]))
                else:
                    wn, hn = fs.getNode("image_width"), fs.getNode("image_height")
                    if not wn.empty() and not hn.empty():
                        if not (wn.isReal() or wn.isInt()) or not (hn.isReal() or hn.isInt()):
                            raise InputError(f"--import-opencv: {str(p)!r}: image_width/image_height are not numbers")
                        size = (int(wn.real()), int(hn.real()))
        finally:
            fs.release()
    missing = [k for k in ("K1", "D1", "K2", "D2", "R", "T") if found.get(k) is None]
    if missing:
        raise InputError(f"--import-opencv: missing field(s) {missing} in {[str(p) for p in paths]}")
    if imagersize is not None:
        size = (int(imagersize[0]), int(imagersize[1]))
    if size is None:
        raise InputError("--import-opencv: the file has no imageSize; give --imagersize WxH")
    K1, K2 = found["K1"], found["K2"]
    R = found["R"]
    T = found["T"].ravel()
    if K1.shape != (3, 3) or K2.shape != (3, 3):
        raise InputError(f"--import-opencv: K1, K2 must be 3x3, got {K1.shape}, {K2.shape}")
    if R.shape == (3, 1) or R.shape == (1, 3):
        R = cv2.Rodrigues(R.reshape(3, 1))[0]
    if R.shape != (3, 3) or T.shape != (3,):
        raise InputError(f"--import-opencv: R must be 3x3 (or a Rodrigues 3-vector), T a 3-vector; got {R.shape}, {T.shape}")
    if abs(np.linalg.det(R) - 1.0) > 1e-3:
        raise InputError(f"--import-opencv: R is not a rotation (det = {np.linalg.det(R):.6f})")
    check_baseline_units(float(np.linalg.norm(T)), source=f"--import-opencv {origin['T']!r} (T)")
    if size[0] < 1 or size[1] < 1:
        raise InputError(f"--import-opencv: image size {size[0]}x{size[1]} is not positive")
    D1, D2 = found["D1"].ravel(), found["D2"].ravel()
    return {"K1": K1, "D1": D1, "K2": K2, "D2": D2, "R": R, "T": T, "imagersize": size}


def _pad_distortion(d: NDArray) -> tuple[str, NDArray]:
    n = d.size
    for k in sorted(_OPENCV_LENSMODELS):
        if n <= k:
            dd = np.zeros(k)
            dd[:n] = d
            if n not in (4, 5, 8, 12) and n > 0:
                logger.warning("distortion with %d coefficients padded with zeros to %d", n, k)
            return _OPENCV_LENSMODELS[k], dd
    raise InputError(f"--import-opencv: {n} distortion coefficients are not supported (tilted models: 14)")


def models_from_opencv(cal: dict) -> tuple[object, object]:
    """Build mrcal models (left identity, right ``rt_cam_ref = rt_right_left``) from :func:`read_opencv_stereo`."""
    lm1, d1 = _pad_distortion(cal["D1"])
    lm2, d2 = _pad_distortion(cal["D2"])
    lm = lm1 if mrcal.lensmodel_num_params(lm1) >= mrcal.lensmodel_num_params(lm2) else lm2
    n = mrcal.lensmodel_num_params(lm) - 4
    d1 = np.concatenate([d1, np.zeros(n - d1.size)])
    d2 = np.concatenate([d2, np.zeros(n - d2.size)])
    K1, K2 = cal["K1"], cal["K2"]
    i1 = np.concatenate([[K1[0, 0], K1[1, 1], K1[0, 2], K1[1, 2]], d1])
    i2 = np.concatenate([[K2[0, 0], K2[1, 1], K2[0, 2], K2[1, 2]], d2])
    if abs(K1[0, 1]) > 1e-9 or abs(K2[0, 1]) > 1e-9:
        logger.warning("--import-opencv: the camera-matrix skew is not representable in mrcal and is dropped")
    rt = np.concatenate([cv2.Rodrigues(np.asarray(cal["R"], dtype=np.float64))[0].ravel(), cal["T"]])
    size = cal["imagersize"]
    left = mrcal.cameramodel(intrinsics=(lm, i1), imagersize=size, rt_cam_ref=np.zeros(6))
    right = mrcal.cameramodel(intrinsics=(lm, i2), imagersize=size, rt_cam_ref=rt)
    return left, right


def write_opencv_stereo(path: str | os.PathLike, *, K1, D1, K2, D2, R, T, imagersize) -> None:
    """Write ``K1 D1 K2 D2 R T imageSize`` in OpenCV FileStorage format (for tests and exports)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in (("K1", K1), ("D1", D1), ("K2", K2), ("D2", D2), ("R", R), ("T", T)):
        fs.write(k, np.asarray(v, dtype=np.float64))
    fs.write("imageSize", np.array(imagersize, dtype=np.float64).reshape(1, 2))
    fs.release()


# ------------------------------------------------------------------------------------------ rig output
#: every file a rig directory may hold that this project writes (nothing else there is ever touched)
RIG_FILES = ("left.cameramodel", "right.cameramodel", "calibration.json", "report.png", "corners.vnl")
#: a directory holding one of these is a rig directory
_RIG_MARKERS = ("left.cameramodel", "right.cameramodel", "calibration.json")
_TMP_PREFIX = ".suture-strain-rig.tmp-"


def check_rig_out(out_dir: str | os.PathLike, *, force: bool = False) -> Path:
    """Check that ``out_dir`` may receive a rig, before any work is done.

    ``out_dir`` may be missing (it is created on success), an empty directory, or a rig directory
    (one holding ``left.cameramodel``, ``right.cameramodel`` or ``calibration.json``). A non-empty
    directory that is not a rig is refused unless ``force``: then the rig's files are written beside the
    others. Only the rig's own files (:data:`RIG_FILES`) are ever written or removed.

    Raises
    ------
    InputError
        ``out_dir`` is a file, or a non-empty directory that is not a rig (without ``force``); the message
        names the files found there.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {str(out)!r} exists and is not a directory")
    if out.is_dir() and not force:
        try:
            names = sorted(p.name for p in out.iterdir() if not p.name.startswith(_TMP_PREFIX))
        except OSError as e:
            raise InputError(f"--out: cannot list {str(out)!r}: {e}") from e
        if names and not any(n in names for n in _RIG_MARKERS):
            shown = ", ".join(names[:8]) + (f", ... ({len(names)} entries)" if len(names) > 8 else "")
            raise InputError(
                f"--out: {str(out)!r} is not a rig directory and not empty ({shown}); give a new or empty "
                f"directory, or --force to write the rig's files ({', '.join(RIG_FILES)}) beside these "
                "(nothing else there is touched)"
            )
    return out


def write_rig_atomically(out_dir: str | os.PathLike, writer: Callable[[Path], None], *, force: bool = False) -> Path:
    """Run ``writer(tmpdir)`` in a temporary directory, then move the rig's files into ``out_dir``.

    Nothing is left half-written: on any exception the temporary directory is removed and ``out_dir``
    is untouched. A new ``out_dir`` is created by renaming the finished temporary directory; into an
    existing one each file of :data:`RIG_FILES` the writer made is moved with an atomic rename, a rig file
    it did not make this time (e.g. the report of an earlier calibration, before an OpenCV import) is
    removed, and every other entry of ``out_dir`` is left alone. ``writer`` may write only
    :data:`RIG_FILES`.

    Raises
    ------
    InputError
        See :func:`check_rig_out`; or ``out_dir`` (its parent) cannot be written.
    """
    out = check_rig_out(out_dir, force=force)
    exists = out.is_dir()
    where = out if exists else (out.parent if str(out.parent) else Path("."))
    try:
        if not exists:
            where.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=_TMP_PREFIX, dir=where))
    except OSError as e:
        raise InputError(f"--out: cannot write into {str(where)!r}: {e}") from e
    try:
        writer(tmp)
        made = sorted(p.name for p in tmp.iterdir())
        unknown = [n for n in made if n not in RIG_FILES]
        if unknown:
            raise RuntimeError(f"rig writer made files outside RIG_FILES: {unknown}")
        if not exists:
            os.rename(tmp, out)
            return out
        for name in made:
            os.replace(tmp / name, out / name)
        for name in RIG_FILES:
            if name not in made and (out / name).is_file():
                (out / name).unlink()
        tmp.rmdir()
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise InputError(f"--out: cannot write the rig into {str(out)!r}: {e}") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
