"""Writers for measured records: JSONL (flushed per record), CSV, a strain plot and an overlay video.

Nothing measured is ever lost: :class:`JsonlWriter` and :class:`CsvWriter` flush after every record, so
a source that dies, a ``KeyboardInterrupt`` or a crash later on leaves every record written so far on
disk. The plot (strain vs time with the +-1 sigma band, like Martell et al. 2011 Fig. 9) and the overlay
video (line, numbered markers and the live strain, like their Fig. 7) are human displays and show
strain in **percent**; files and records keep fractions (``docs/conventions.md``).
"""

from __future__ import annotations

import csv
import logging
import math
import os
from collections.abc import Sequence
from typing import IO, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError
from service.schema import StrainRecord
from service.sources import Frame

__all__ = ["CSV_COLUMNS", "CsvWriter", "JsonlWriter", "OverlayWriter", "Outputs", "StrainPlot"]

log = logging.getLogger(__name__)

#: Scalar columns of the CSV output (strain values are fractions, as in the JSONL).
CSV_COLUMNS = ("frame", "t_s", "status", "reason", "strain", "strain_sigma", "length_mm",
               "reference_length_mm", "angle_deg", "visible_strain", "visible_strain_left",
               "visible_strain_right", "residual_px", "n_markers")


def _open_text(path: str, what: str) -> IO[str]:
    try:
        parent = os.path.dirname(os.path.abspath(path))
        os.makedirs(parent, exist_ok=True)
        return open(path, "w", encoding="utf-8", newline="")
    except OSError as exc:
        raise InputError(f"{what} {path!r}: cannot be written ({exc.strerror})") from None


def _check_writable(path: str, what: str) -> None:
    parent = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path) or not os.path.isdir(parent) or not os.access(parent, os.W_OK):
        raise InputError(f"{what} {path!r}: cannot be written (not a writable file path)")


class JsonlWriter:
    """One ``suture_strain/v1`` JSON object per line, flushed after every record."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._f = _open_text(path, "output file")
        self.count = 0

    def write(self, record: StrainRecord) -> None:
        self._f.write(record.to_json() + "\n")
        self._f.flush()
        self.count += 1

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            try:
                os.fsync(self._f.fileno())
            except OSError:  # pragma: no cover - e.g. a pipe
                pass
            self._f.close()

    def __enter__(self) -> JsonlWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _num(value: Any) -> str:
    return "" if value is None else repr(float(value))


class CsvWriter:
    """The scalar fields of each record (:data:`CSV_COLUMNS`), one row per frame, flushed per row."""

    def __init__(self, path: str) -> None:
        self.path = path
        self._f = _open_text(path, "CSV file")
        self._w = csv.writer(self._f)
        self._w.writerow(CSV_COLUMNS)
        self._f.flush()

    def write(self, record: StrainRecord) -> None:
        markers = record.markers_px_left or record.markers_px or record.markers_mm or ()
        row = [record.frame, repr(record.t_s), record.status, record.reason]
        row += [_num(getattr(record, c)) for c in CSV_COLUMNS[4:-1]]
        row.append(len(markers))
        self._w.writerow(row)
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> CsvWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class StrainPlot:
    """Strain (%) vs time (s) with the +-1 sigma band; written as PNG on :meth:`close`.

    Frames without a strain (status other than ``ok``) are gaps in the curve and are marked along
    the bottom axis by status.
    """

    def __init__(self, path: str, *, title: str = "suture strain") -> None:
        _check_writable(path, "plot file")
        if not path.lower().endswith(".png"):
            raise InputError(f"plot file {path!r}: must end in .png")
        self.path = path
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
        fig.savefig(self.path)
        log.info("wrote plot %s (%d frames)", self.path, len(self._t))
        self._t = None  # type: ignore[assignment]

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

    def __init__(self, path: str, *, fps: float) -> None:
        _check_writable(path, "overlay file")
        self.path = path
        self.fps = fps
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
            self._vw = cv2.VideoWriter(self.path, cv2.VideoWriter_fourcc(*"MJPG"), self.fps, (w, h))
            if not self._vw.isOpened():
                raise InputError(f"overlay file {self.path!r}: OpenCV cannot write an MJPG video there")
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
        if self._vw is not None:
            self._vw.release()
            self._vw = None

    def __enter__(self) -> OverlayWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Outputs:
    """All requested writers behind one ``write(frame, record)`` / ``close()``.

    Parameters
    ----------
    out : str, optional
        JSONL path (flushed per record).
    csv_path, plot, overlay : str, optional
        CSV path, PNG plot path, MJPG overlay video path.
    fps : float
        Frame rate of the overlay video (frames/s).
    title : str
        Plot title.

    Raises
    ------
    InputError
        When a path cannot be written (checked before any frame is processed).
    """

    def __init__(self, *, out: str | None = None, csv_path: str | None = None, plot: str | None = None,
                 overlay: str | None = None, fps: float = 30.0, title: str = "suture strain") -> None:
        self._writers: list[Any] = []
        try:
            self.plot = StrainPlot(plot, title=title) if plot else None
            self.overlay = OverlayWriter(overlay, fps=fps) if overlay else None
            self.jsonl = JsonlWriter(out) if out else None
            self.csv = CsvWriter(csv_path) if csv_path else None
        except BaseException:
            for w in (getattr(self, "jsonl", None), getattr(self, "csv", None)):
                if w is not None:
                    w.close()
            raise

    def write(self, frame: Frame | None, record: StrainRecord) -> None:
        """Write one record everywhere (the JSONL first: it is the one that must never be lost)."""
        if self.jsonl is not None:
            self.jsonl.write(record)
        if self.csv is not None:
            self.csv.write(record)
        if self.plot is not None:
            self.plot.write(record)
        if self.overlay is not None and frame is not None:
            self.overlay.write(frame, record)

    def close(self) -> None:
        """Close every writer; the files that stream are closed first, the plot is drawn last."""
        for w in (self.jsonl, self.csv, self.overlay, self.plot):
            if w is not None:
                try:
                    w.close()
                except Exception:  # noqa: BLE001 - one failing writer must not lose the others
                    log.exception("closing %s failed", type(w).__name__)

    def __enter__(self) -> Outputs:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
