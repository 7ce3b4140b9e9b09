"""Writers for measured records: JSONL (flushed per record), CSV, a strain plot and an overlay video.

Nothing measured is ever lost, and nothing that exists is destroyed by a run that cannot start:

- :func:`check_output_paths` checks every output path (extension, not a directory, its directory exists or can
  be created, a file can be created or appended there, no two outputs the same file, no output an input)
  *before any is opened*; :class:`Outputs` calls it first, so a bad ``--csv`` leaves an existing ``--out``
  untouched.
- JSONL and CSV are **streamed into the named file** (opened, i.e. truncated, only once every check has
  passed): each record is one whole line written with one ``write`` and flushed, so a crash, ``kill -9``, a
  ``KeyboardInterrupt`` or ``tail -f`` sees every record written so far, in the file the user named. A failed
  write (disk full, device error) raises :class:`OutputError` naming the file and the number of complete
  lines kept; a partly written line is cut off again (``ftruncate`` to the last complete line), so the file
  never ends in half a line.
- The plot (drawn at the end) and the overlay video are written to a temporary file in the same directory
  and **renamed over the target** when complete (``os.replace``, atomic): a run that fails or is killed
  leaves an existing plot or overlay as it was.

The plot (strain vs time with the +-1 sigma band, like Martell et al. 2011 Fig. 9) and the overlay video
(line, numbered markers and the live strain, like their Fig. 7) are human displays and show strain in
**percent**; files and records keep fractions (``docs/conventions.md``).
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import stat
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError, SutureStrainError
from service.schema import StrainRecord
from service.sources import Frame

__all__ = ["CSV_COLUMNS", "CsvWriter", "JsonlWriter", "OUTPUT_KINDS", "OutputError", "OverlayWriter", "Outputs",
           "StrainPlot", "check_output_paths"]

log = logging.getLogger(__name__)

#: Scalar columns of the CSV output (strain values are fractions, as in the JSONL).
CSV_COLUMNS = ("frame", "t_s", "status", "reason", "strain", "strain_sigma", "length_mm",
               "reference_length_mm", "angle_deg", "visible_strain", "visible_strain_left",
               "visible_strain_right", "residual_px", "n_markers")

#: kind -> (what it is, for messages; accepted file name endings; streamed into the named file)
OUTPUT_KINDS: dict[str, tuple[str, tuple[str, ...], bool]] = {
    "jsonl": ("output file", (".jsonl", ".json", ".ndjson"), True),
    "csv": ("CSV file", (".csv",), True),
    "plot": ("plot file", (".png",), False),
    "overlay": ("overlay file", (".avi",), False),
    "mcap": ("MCAP file", (".mcap",), True),       # written by service.mcap_out (streamed, in place)
}


class OutputError(SutureStrainError):
    """An output file could not be written while measuring (disk full, device error, file system gone).

    Not bad input: the command line exits with :attr:`exit_code` 1 (``service.cli``). The message names the
    file; every complete record written before is kept.
    """

    exit_code = 1


def _label(option: str | None, kind: str, path: str) -> str:
    return f"{option or OUTPUT_KINDS[kind][0]} {path!r}"


def _probe_directory(directory: str) -> str | None:
    """Why no file can be created in ``directory`` (an existing directory), or None: a real probe (a temporary
    file created and removed), which also catches read-only mounts, /proc and root's ``os.access`` optimism."""
    try:
        fd, tmp = tempfile.mkstemp(dir=directory, prefix=".suture-strain-probe-")
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(tmp)
    return None


def _check_one(option: str | None, kind: str, path: str) -> None:
    what, suffixes, streamed = OUTPUT_KINDS[kind]
    label = _label(option, kind, path)
    if os.path.isdir(path):
        raise InputError(f"{label}: is a directory")
    if os.path.lexists(path) and not os.path.exists(path):
        raise InputError(f"{label}: is a broken symbolic link")
    mode = os.stat(path).st_mode if os.path.exists(path) else None
    if not (streamed and mode is not None and (stat.S_ISCHR(mode) or stat.S_ISFIFO(mode))):
        if not path.lower().endswith(suffixes):  # a device or a pipe (/dev/stdout) may be named anything
            raise InputError(f"{label}: must end in {' or '.join(suffixes)}")
    if mode is not None:
        if stat.S_ISREG(mode):
            try:  # append mode: proves the file can be written without truncating it
                with open(path, "ab"):
                    pass
            except OSError as exc:
                raise InputError(f"{label}: cannot be written ({exc.strerror})") from None
            return
        if not streamed:
            raise InputError(f"{label}: exists and is not a regular file")
        try:  # a device or a pipe (e.g. /dev/null, /dev/stdout): non-blocking, so a FIFO without reader fails
            os.close(os.open(path, os.O_WRONLY | os.O_APPEND | os.O_NONBLOCK))
        except OSError as exc:
            raise InputError(f"{label}: cannot be written ({exc.strerror})") from None
        return
    parent = os.path.dirname(os.path.abspath(path))
    existing = parent
    while not os.path.exists(existing):
        existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
        raise InputError(f"{label}: cannot be written ({existing!r} is not a directory)")
    if existing != parent and not streamed:
        raise InputError(f"{label}: cannot be written (directory {parent!r} does not exist)")
    why = _probe_directory(existing)
    if why is not None:
        raise InputError(f"{label}: cannot be written (cannot create a file in {existing!r}: {why})")


def check_output_paths(outputs: Iterable[tuple[str | None, str, str | None]], *,
                       inputs: Iterable[str | int | None] = ()) -> None:
    """Check every output path before any output is opened (nothing is created or truncated here).

    Use it before anything that could fail after a file has been opened (``measure`` calls it before opening
    its source; ``serve --record`` before opening its Zenoh session), then open the writers.

    Parameters
    ----------
    outputs : iterable of (option, kind, path)
        ``option`` names the command-line option in messages (``"--out"``, ``"--record"``; may be None),
        ``kind`` is a key of :data:`OUTPUT_KINDS` (``"jsonl"``, ``"csv"``, ``"plot"``, ``"overlay"``), ``path``
        the file (None: not requested, skipped).
    inputs : iterable of str, optional
        Input sources (files) that no output may overwrite.

    Raises
    ------
    InputError
        Naming the option and the path: a wrong extension, a directory, a directory that does not exist (the
        plot and the overlay; JSONL and CSV directories are created) or where no file can be created, an
        existing file that cannot be written, two outputs that are the same file, an output that is an input.
    """
    seen: list[tuple[str, str | None, str, str]] = []
    ins = {os.path.realpath(str(p)): str(p) for p in inputs if isinstance(p, str) and os.path.exists(p)}
    for option, kind, path in outputs:
        if path is None:
            continue
        if kind not in OUTPUT_KINDS:
            raise InputError(f"unknown output kind {kind!r} (one of {sorted(OUTPUT_KINDS)})")
        path = os.fspath(path)
        real = os.path.realpath(path)
        if real in ins:
            raise InputError(f"{_label(option, kind, path)} is also an input source: refusing to overwrite it")
        for other_opt, other_kind, other_path, other_real in seen:
            both = os.path.exists(path) and os.path.exists(other_path)
            if both and not stat.S_ISREG(os.stat(path).st_mode):
                continue  # a device (/dev/null) may take several outputs
            if real == other_real or (both and os.path.samefile(path, other_path)):
                raise InputError(f"{_label(option, kind, path)} and {_label(other_opt, other_kind, other_path)} "
                                 "are the same file")
        _check_one(option, kind, path)
        seen.append((option, kind, path, real))


class _LineFile:
    """A text file written one whole line per ``os.write`` (no buffer), truncated back on a failed write."""

    def __init__(self, path: str, label: str) -> None:
        self.path, self.label = path, label
        parent = os.path.dirname(os.path.abspath(path))
        try:
            os.makedirs(parent, exist_ok=True)
            self._fd: int | None = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        except OSError as exc:
            raise InputError(f"{label}: cannot be written ({exc.strerror})") from None
        self._regular = stat.S_ISREG(os.fstat(self._fd).st_mode)
        self._good = 0        # bytes of complete lines
        self.lines = 0        # complete lines written
        self.failed: str | None = None

    def fileno(self) -> int:
        return -1 if self._fd is None else self._fd

    def write_line(self, text: str) -> None:
        """Write ``text``, one whole line with its line end; :class:`OutputError` (naming the file) when it
        cannot be written."""
        if self._fd is None:
            raise OutputError(f"{self.label}: already closed" if self.failed is None else self.failed)
        data = text.encode("utf-8")
        view = memoryview(data)
        try:
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
        except OSError as exc:
            kept = f"{self.lines} complete line{'s' if self.lines != 1 else ''} kept"
            if not self._cut_back() and self._regular:
                kept += " (the last line may be cut)"
            self.failed = f"{self.label}: cannot be written ({exc.strerror or exc}); {kept}"
            self.close()
            raise OutputError(self.failed) from None
        except BaseException:  # e.g. Ctrl-C between two parts of a line: no half line either
            if len(view) != len(data):
                self._cut_back()
            raise
        self._good += len(data)
        self.lines += 1

    def _cut_back(self) -> bool:
        """Truncate to the last complete line (regular files); False when that is not possible."""
        if not self._regular or self._fd is None:
            return False
        try:
            os.ftruncate(self._fd, self._good)
            os.lseek(self._fd, self._good, os.SEEK_SET)
        except OSError:
            return False
        return True

    def close(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            try:
                if self._regular:
                    os.fsync(fd)
            except OSError as exc:  # pragma: no cover - the data are written (and flushed to the kernel)
                log.warning("%s: fsync failed (%s)", self.label, exc.strerror)
            finally:
                os.close(fd)


class JsonlWriter:
    """One ``suture_strain/v1`` JSON object per line, each written whole and flushed (see the module docstring).

    Parameters
    ----------
    path : str
        The file; opened (truncated) here: check it first with :func:`check_output_paths`.
    option : str, optional
        The command-line option, for messages (``"--out"``, ``"--record"``).
    """

    def __init__(self, path: str, *, option: str | None = None) -> None:
        self.path = path
        self._f = _LineFile(path, _label(option, "jsonl", path))

    @property
    def count(self) -> int:
        """Records written (complete lines)."""
        return self._f.lines

    def fileno(self) -> int:
        return self._f.fileno()

    def write(self, record: StrainRecord | Mapping[str, Any]) -> None:
        """Write a record (or an already encoded mapping / JSON text); :class:`OutputError` on a failed write."""
        if isinstance(record, StrainRecord):
            text = record.to_json()
        elif isinstance(record, str):
            text = record
        else:
            import json

            text = json.dumps(dict(record), allow_nan=False, separators=(",", ":"))
        if "\n" in text:
            raise InputError("a JSONL record must be one line")
        self._f.write_line(text + "\n")

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _num(value: Any) -> str:
    return "" if value is None else repr(float(value))


class CsvWriter:
    """The scalar fields of each record (:data:`CSV_COLUMNS`), one row per frame, each row written whole."""

    def __init__(self, path: str, *, option: str | None = None) -> None:
        self.path = path
        self._f = _LineFile(path, _label(option, "csv", path))
        self._buf = io.StringIO()
        self._w = csv.writer(self._buf)
        self._row(CSV_COLUMNS)

    def _row(self, row: Sequence[Any]) -> None:
        self._buf.seek(0)
        self._buf.truncate()
        self._w.writerow(row)
        self._f.write_line(self._buf.getvalue())

    def write(self, record: StrainRecord) -> None:
        markers = record.markers_px_left or record.markers_px or record.markers_mm or ()
        row = [record.frame, repr(record.t_s), record.status, record.reason]
        row += [_num(getattr(record, c)) for c in CSV_COLUMNS[4:-1]]
        row.append(len(markers))
        self._row(row)

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> CsvWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _umask() -> int:
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


class _Replacement:
    """A temporary file next to ``path`` (same directory, same extension), renamed over it by :meth:`commit`
    (``os.replace``: atomic) or removed by :meth:`discard`. A symbolic link's target is replaced, not the link."""

    def __init__(self, path: str, label: str) -> None:
        self.label = label
        self.target = os.path.realpath(path)
        directory, name = os.path.split(self.target)
        root, ext = os.path.splitext(name)
        try:
            fd, self.tmp = tempfile.mkstemp(dir=directory, prefix=f".{root}.", suffix=f".part{ext}")
        except OSError as exc:
            raise OutputError(f"{label}: cannot be written ({exc.strerror})") from None
        os.close(fd)

    def commit(self) -> None:
        try:
            mode = (stat.S_IMODE(os.stat(self.target).st_mode) if os.path.exists(self.target)
                    else 0o666 & ~_umask())
            os.chmod(self.tmp, mode)
            os.replace(self.tmp, self.target)
        except OSError as exc:
            self.discard()
            raise OutputError(f"{self.label}: cannot be written ({exc.strerror})") from None

    def discard(self) -> None:
        try:
            os.unlink(self.tmp)
        except FileNotFoundError:
            pass


class StrainPlot:
    """Strain (%) vs time (s) with the +-1 sigma band; written as PNG on :meth:`close`.

    Frames without a strain (status other than ``ok``) are gaps in the curve and are marked along
    the bottom axis by status.
    """

    def __init__(self, path: str, *, title: str = "suture strain", option: str | None = None) -> None:
        self.path = path
        self.label = _label(option, "plot", path)
        self.title = title
        self._t: list[float] = []
        self._s: list[float] = []
        self._sig: list[float] = []
        self._vis: list[float] = []
        self._status: list[str] = []

    def write(self, record: StrainRecord) -> None:
        nan = math.nan
        self._t.append(record.t_s)
        self._s.append(record.strain if record.strain is not None else nan)
        self._sig.append(record.strain_sigma if record.strain_sigma is not None else nan)
        vis = record.visible_strain_left if record.markers_mm is not None else None
        self._vis.append(vis if vis is not None and record.status == "ok" else nan)
        self._status.append(record.status)

    def close(self) -> None:
        if self._t is None:
            return
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        t = np.asarray(self._t)
        s = 100.0 * np.asarray(self._s)
        sig = 100.0 * np.asarray(self._sig)
        vis = 100.0 * np.asarray(self._vis)
        has_vis = bool(np.isfinite(vis).any())
        fig = Figure(figsize=(9, 6.5 if has_vis else 4.5), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(2 if has_vis else 1, 1, 1)
        if np.isfinite(sig).any():
            ax.fill_between(t, s - sig, s + sig, where=np.isfinite(s) & np.isfinite(sig), color="tab:blue",
                            alpha=0.3, linewidth=0, label="±1 sigma")
        ax.plot(t, s, color="tab:blue", linewidth=1.2, label="strain")
        if has_vis:
            ax2 = fig.add_subplot(2, 1, 2, sharex=ax)
            ax2.plot(t, vis, color="tab:orange", linewidth=1.0, label="visible strain, left view (mono method)")
            ax2.plot(t, s, color="tab:blue", linewidth=1.0, label="total strain (stereo)")
            ax2.set_xlabel("time (s)")
            ax2.set_ylabel("strain (%)")
            ax2.grid(True, alpha=0.3)
            ax2.legend(loc="lower left", fontsize="small")
        bad = [(ti, st) for ti, st in zip(self._t, self._status) if st != "ok"]
        if bad:
            colours = {"tare": "tab:green", "lost": "tab:red", "slack": "tab:purple", "one_view": "tab:brown",
                       "mismatch": "tab:pink", "error": "black"}
            for st in sorted({b[1] for b in bad}):
                tt = [b[0] for b in bad if b[1] == st]
                ax.plot(tt, np.zeros(len(tt)), "|", color=colours.get(st, "grey"), markersize=8,
                        transform=ax.get_xaxis_transform(), label=f"{st} ({len(tt)} frames)")
        if not has_vis:
            ax.set_xlabel("time (s)")
        ax.set_ylabel("strain (%)")
        ax.set_title(self.title)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize="small")
        fig.tight_layout()
        n = len(self._t)
        self._t = None  # type: ignore[assignment]
        rep = _Replacement(self.path, self.label)
        try:
            fig.savefig(rep.tmp, format="png")
        except OSError as exc:
            rep.discard()
            raise OutputError(f"{self.label}: cannot be written ({exc.strerror or exc})") from None
        except BaseException:
            rep.discard()
            raise
        rep.commit()
        log.info("wrote plot %s (%d frames)", self.path, n)

    def __enter__(self) -> StrainPlot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _draw_view(img: NDArray[np.uint8], markers: Sequence[Sequence[float]] | None, colour) -> NDArray[np.uint8]:
    out = img.copy()
    if not markers:
        return out
    q = np.asarray(markers, dtype=np.float64)
    scale = max(1, round(out.shape[1] / 640))
    if len(q) >= 2:
        d = q[-1] - q[0]
        d /= max(np.linalg.norm(d), 1e-9)
        ext = 0.15 * np.linalg.norm(q[-1] - q[0])
        a = tuple(int(round(v)) for v in q[0] - ext * d)
        b = tuple(int(round(v)) for v in q[-1] + ext * d)
        cv2.line(out, a, b, colour, scale, cv2.LINE_AA)
    for i, (x, y) in enumerate(q):
        c = (int(round(x)), int(round(y)))
        cv2.circle(out, c, 4 * scale, (0, 255, 255), scale, cv2.LINE_AA)
        cv2.putText(out, str(i + 1), (c[0] + 5 * scale, c[1] - 6 * scale), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45 * scale, (0, 255, 255), scale, cv2.LINE_AA)
    return out


class OverlayWriter:
    """An MJPG video of the input with the suture line, numbered markers and the live strain in %.

    Stereo frames are written side by side (left | right) with each view's markers.
    """

    def __init__(self, path: str, *, fps: float, option: str | None = None) -> None:
        self.path = path
        self.label = _label(option, "overlay", path)
        self.fps = fps
        self._rep: _Replacement | None = None
        self._vw: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None
        self.count = 0

    def write(self, frame: Frame, record: StrainRecord) -> None:
        if frame.left is None:
            if self._size is None:
                return  # nothing to show yet, and no size to draw a blank frame
            img = np.zeros((self._size[1], self._size[0], 3), np.uint8)
        else:
            left = _draw_view(frame.left, record.markers_px_left or record.markers_px, (0, 200, 0))
            if frame.right is not None:
                img = np.hstack([left, _draw_view(frame.right, record.markers_px_right, (0, 200, 0))])
            else:
                img = left
        h, w = img.shape[:2]
        if self._vw is None:
            self._size = (w, h)
            self._rep = _Replacement(self.path, self.label)
            self._vw = cv2.VideoWriter(self._rep.tmp, cv2.VideoWriter_fourcc(*"MJPG"), self.fps, (w, h))
            if not self._vw.isOpened():
                self._vw = None
                self._rep.discard()
                raise OutputError(f"{self.label}: OpenCV cannot write an MJPG video there")
        elif (w, h) != self._size:
            img = cv2.resize(img, self._size)
        scale = max(1, round(self._size[0] / 1280))
        if record.status == "ok" and record.strain is not None:
            text = f"strain {100.0 * record.strain:+.3f} %"
            if record.strain_sigma is not None:
                text += f" +- {100.0 * record.strain_sigma:.3f} %"
            colour = (0, 255, 0)
        else:
            text = f"{record.status}: {record.reason}"[:80]
            colour = (0, 0, 255)
        org = (10 * scale, 30 * scale)
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.8 * scale, (0, 0, 0), 4 * scale, cv2.LINE_AA)
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.8 * scale, colour, 2 * scale, cv2.LINE_AA)
        cv2.putText(img, f"frame {record.frame}  t = {record.t_s:.2f} s", (10 * scale, 60 * scale),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (255, 255, 255), scale, cv2.LINE_AA)
        self._vw.write(img)
        self.count += 1

    def close(self) -> None:
        """Finish the video and rename it over the target (nothing is written when no frame came)."""
        if self._vw is not None:
            self._vw.release()
            self._vw = None
            rep, self._rep = self._rep, None
            if not os.path.getsize(rep.tmp) > 0:
                rep.discard()
                raise OutputError(f"{self.label}: cannot be written (the video is empty: disk full?)")
            rep.commit()

    def __enter__(self) -> OverlayWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Outputs:
    """All requested writers behind one ``write(frame, record)`` / ``close()``.

    Every path is checked (:func:`check_output_paths`) before any file is opened, so a bad one leaves the
    others (and any existing file) untouched.

    Parameters
    ----------
    out : str, optional
        JSONL path (one whole line per record, flushed).
    csv_path, plot, overlay : str, optional
        CSV path, PNG plot path, MJPG overlay video path.
    fps : float
        Frame rate of the overlay video (frames/s).
    title : str
        Plot title.
    options : mapping of str to str, optional
        Command-line option of each output, for messages: keys ``out``, ``csv_path``, ``plot``, ``overlay``.
    inputs : iterable of str
        Input files no output may overwrite.

    Raises
    ------
    InputError
        When a path cannot be written (checked before any frame is processed).
    """

    def __init__(self, *, out: str | None = None, csv_path: str | None = None, plot: str | None = None,
                 overlay: str | None = None, fps: float = 30.0, title: str = "suture strain",
                 options: Mapping[str, str] | None = None, inputs: Iterable[str | int | None] = ()) -> None:
        opt = dict(options or {})
        check_output_paths([(opt.get("out"), "jsonl", out), (opt.get("csv_path"), "csv", csv_path),
                            (opt.get("plot"), "plot", plot), (opt.get("overlay"), "overlay", overlay)],
                           inputs=inputs)
        self.plot = StrainPlot(plot, title=title, option=opt.get("plot")) if plot else None
        self.overlay = OverlayWriter(overlay, fps=fps, option=opt.get("overlay")) if overlay else None
        self.jsonl = self.csv = None
        # the CSV first: its header is written on opening, so a device that fails (a full disk) fails before the
        # JSONL, the output that matters, is truncated
        self.csv = CsvWriter(csv_path, option=opt.get("csv_path")) if csv_path else None
        try:
            self.jsonl = JsonlWriter(out, option=opt.get("out")) if out else None
        except BaseException:
            if self.csv is not None:
                self.csv.close()
            raise

    def write(self, frame: Frame | None, record: StrainRecord) -> None:
        """Write one record everywhere (the JSONL first: it is the one that must never be lost).

        Raises :class:`OutputError` when a file cannot be written (the record is then in none of the later
        outputs, so they all end at the same record or one before).
        """
        if self.jsonl is not None:
            self.jsonl.write(record)
        if self.csv is not None:
            self.csv.write(record)
        if self.plot is not None:
            self.plot.write(record)
        if self.overlay is not None and frame is not None:
            self.overlay.write(frame, record)

    def close(self) -> None:
        """Close every writer (the streamed files first, the plot drawn last), then raise :class:`OutputError`
        naming every output that could not be finished (one failing writer does not lose the others)."""
        failed = []
        for w in (self.jsonl, self.csv, self.overlay, self.plot):
            if w is not None:
                try:
                    w.close()
                except OutputError as exc:
                    failed.append(str(exc))
        self.jsonl = self.csv = self.overlay = self.plot = None
        if failed:
            raise OutputError("; ".join(failed))

    def __enter__(self) -> Outputs:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
