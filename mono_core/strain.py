"""Strain from marker positions: the reference (tare) and visible (2D) strain, one-point or two-point.

Strain is a dimensionless fraction (0.002 = 0.2 %), ``length / reference_length - 1``
(``docs/conventions.md``). Lengths may be px (visible, mono) or mm (stereo): :class:`Tare` is unit-free.

- Two-point: the distance between the two chosen markers in the same frame.
- One-point (the paper's one-end-fixed test): the first chosen marker is treated as fixed at its tare position;
  the length is from that tare position to the second marker's current position. Only the second marker's
  localisation noise enters, but motion of the first marker is (wrongly) read as strain: use it only when that
  end is clamped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ._checks import check_positive
from .errors import InputError

log = logging.getLogger(__name__)


def strain_from_lengths(length: float | NDArray[np.float64], reference_length: float,
                        ) -> float | NDArray[np.float64]:
    """``length / reference_length - 1`` (fraction). Raises InputError unless ``reference_length > 0``."""
    check_positive(reference_length, name="reference_length")
    return np.asarray(length, dtype=np.float64) / reference_length - 1.0


def visible_length(markers_px: NDArray[np.float64], *, i: int, j: int,
                   anchor_px: NDArray[np.float64] | None = None) -> float:
    """Visible length between markers ``i`` and ``j`` (rows of ``markers_px``), px.

    Parameters
    ----------
    markers_px : (N, 2) float
        Marker centres (x, y) px, ordered along the suture.
    i, j : int
        Row indices, ``i != j``.
    anchor_px : (2,) float, optional
        One-point tracking: the tare position of marker ``i``, used instead of its current position.
    """
    m = np.asarray(markers_px, dtype=np.float64)
    if m.ndim != 2 or m.shape[1] not in (2, 3):
        raise InputError(f"markers_px must have shape (N, 2), got {m.shape}")
    n = m.shape[0]
    if not (-n <= i < n and -n <= j < n) or (i % n) == (j % n):
        raise InputError(f"marker rows i={i}, j={j} invalid for {n} markers")
    a = m[i] if anchor_px is None else np.asarray(anchor_px, dtype=np.float64)
    return float(np.linalg.norm(m[j] - a))


def length_sigma(markers_px: NDArray[np.float64], sigma_px: NDArray[np.float64], *, i: int, j: int,
                 one_point: bool = False) -> float:
    """1-sigma of :func:`visible_length` from along-line marker uncertainties ``sigma_px`` (N,) px.

    Along-line errors project fully onto the i-j direction for a straight suture; independent markers.
    One-point: the anchor is a mean over the tare frames and is neglected.
    """
    s = np.asarray(sigma_px, dtype=np.float64)
    return float(s[j]) if one_point else float(np.hypot(s[i], s[j]))


class Tare:
    """The reference length: the mean over the first ``n_frames`` usable frames, or a given length.

    Shared by mono (px) and stereo (mm). For one-point tracking an *anchor* (the fixed marker's position,
    any dimension) is averaged over the same frames.

    Parameters
    ----------
    n_frames : int
        Frames to average (>= 1). Ignored when ``reference_length`` is given.
    reference_length : float, optional
        A known reference length (same unit as the lengths fed in); then no frames are collected. One-point
        tracking still collects its anchor over ``n_frames`` frames.

    Examples
    --------
    >>> t = Tare(n_frames=2)
    >>> t.add(100.0), t.add(102.0)
    (False, True)
    >>> t.reference_length
    101.0
    """

    def __init__(self, *, n_frames: int = 10, reference_length: float | None = None) -> None:
        check_positive(n_frames, name="n_frames", integer=True, minimum=1, inclusive=True)
        check_positive(reference_length, name="reference_length", allow_none=True)
        self.n_frames = int(n_frames)
        self._given = None if reference_length is None else float(reference_length)
        self.reset()

    def reset(self) -> None:
        """Re-tare: forget the collected frames (a given reference length is kept)."""
        self._lengths: list[float] = []
        self._anchors: list[NDArray[np.float64]] = []
        self._anchor: NDArray[np.float64] | None = None
        self._ref: float | None = self._given

    @property
    def n_collected(self) -> int:
        """Frames collected so far."""
        return len(self._lengths) if self._given is None else len(self._anchors)

    @property
    def reference_length(self) -> float | None:
        """The reference length, or None while collecting."""
        return self._ref

    @property
    def anchor(self) -> NDArray[np.float64] | None:
        """Mean anchor position over the tare frames (one-point), or None."""
        return self._anchor

    def ready(self, *, need_anchor: bool = False) -> bool:
        """True once the reference (and, with ``need_anchor``, the anchor) is known."""
        return self._ref is not None and (not need_anchor or self._anchor is not None)

    def add(self, length: float, anchor: NDArray[np.float64] | None = None) -> bool:
        """Feed one usable frame's length (and anchor). Returns :meth:`ready` (for the anchor if one is given)."""
        if not (np.isfinite(length) and length > 0):
            raise InputError(f"length must be a finite number > 0, got {length!r}")
        need_anchor = anchor is not None
        if self.ready(need_anchor=need_anchor):
            return True
        if self._given is None:
            self._lengths.append(float(length))
        if anchor is not None:
            self._anchors.append(np.asarray(anchor, dtype=np.float64).copy())
        n = self.n_collected
        if n >= self.n_frames:
            if self._given is None:
                self._ref = float(np.mean(self._lengths))
            if self._anchors:
                self._anchor = np.mean(self._anchors, axis=0)
        return self.ready(need_anchor=need_anchor)


@dataclass(frozen=True)
class VisibleStrain:
    """Visible (2D) strain of one frame.

    Attributes
    ----------
    status : str
        ``ok``, ``tare`` (collecting the reference), or the observation's status (``lost``, ``slack``).
    reason : str
    strain : float or None
        Fraction; None unless ``ok``.
    strain_sigma : float or None
        1-sigma of ``strain`` from the markers' ``sigma_px`` (fraction); None unless ``ok``.
    length_px : float or None
        Current visible length (one-point: from the anchor), px.
    reference_length_px : float or None
    """

    status: str
    reason: str = ""
    strain: float | None = None
    strain_sigma: float | None = None
    length_px: float | None = None
    reference_length_px: float | None = None


class VisibleStrainMeter:
    """Visible strain from a stream of :class:`~mono_core.tracker.MonoObservation` (mono mode).

    Parameters
    ----------
    marker_ids : (int, int), optional
        Identities of the two markers measured between; default: the first and last markers of the first
        usable observation.
    one_point : bool
        One-point tracking (the first marker fixed at its tare position) instead of two-point.
    tare_frames : int
        Reference from the first ``tare_frames`` ``ok`` observations.
    reference_length_px : float, optional
        A given visible reference length, px (then no tare frames for two-point).

    Notes
    -----
    When the tracker re-assigns marker identities (``obs.epoch`` changes) a tare reference no longer applies:
    with ``auto_retare`` it is re-collected (status ``tare``); by default the meter reports ``lost`` with the
    reason until :meth:`retare` (the suture may be loaded by then: a strain relative to that state would be
    shown as the strain). A given reference length is kept.
    """

    def __init__(self, *, marker_ids: tuple[int, int] | None = None, one_point: bool = False,
                 tare_frames: int = 10, reference_length_px: float | None = None,
                 auto_retare: bool = False) -> None:
        if marker_ids is not None and (len(marker_ids) != 2 or marker_ids[0] == marker_ids[1]
                                       or min(marker_ids) < 0):
            raise InputError(f"marker_ids must be two different ids >= 0, got {marker_ids!r}")
        self.one_point = bool(one_point)
        self._ids_given = None if marker_ids is None else (int(marker_ids[0]), int(marker_ids[1]))
        self.tare = Tare(n_frames=tare_frames, reference_length=reference_length_px)
        self._ids: tuple[int, int] | None = self._ids_given
        self._epoch: int | None = None
        self._given = reference_length_px is not None
        self.auto_retare = bool(auto_retare)
        self._retare_needed: str | None = None

    def retare(self) -> None:
        """Collect a new reference from the next usable frames."""
        self.tare.reset()
        self._ids = self._ids_given
        self._retare_needed = None

    def update(self, obs) -> VisibleStrain:  # obs: MonoObservation (no import cycle)
        """Visible strain of one observation."""
        if obs.status != "ok":
            return VisibleStrain(obs.status, obs.reason or obs.status)
        if self._epoch is not None and obs.epoch != self._epoch:
            if self._given or self.auto_retare:
                log.info("marker identities re-assigned (epoch %s -> %s): re-tare", self._epoch, obs.epoch)
                self.retare()
            else:
                self.tare.reset()
                self._ids = self._ids_given
                self._retare_needed = ("marker identities changed (re-acquisition): the tare reference no longer "
                                       "applies; tare again to measure")
                log.warning("epoch %s -> %s: %s", self._epoch, obs.epoch, self._retare_needed)
        self._epoch = obs.epoch
        if self._retare_needed is not None:
            return VisibleStrain("lost", self._retare_needed)
        ids = list(int(v) for v in obs.marker_ids)
        if self._ids is None:
            if len(ids) < 2:
                return VisibleStrain("lost", "fewer than 2 markers")
            self._ids = (ids[0], ids[-1])
        a, b = self._ids
        if a not in ids or b not in ids:
            return VisibleStrain("lost", f"marker id {a if a not in ids else b} not seen")
        i, j = ids.index(a), ids.index(b)
        m = obs.markers_px
        if not self.tare.ready(need_anchor=self.one_point):
            ok = self.tare.add(visible_length(m, i=i, j=j), anchor=m[i] if self.one_point else None)
            if not ok:
                return VisibleStrain("tare", f"collecting reference {self.tare.n_collected}/{self.tare.n_frames}")
        anchor = self.tare.anchor if self.one_point else None
        L = visible_length(m, i=i, j=j, anchor_px=anchor)
        L0 = self.tare.reference_length
        assert L0 is not None
        e = float(strain_from_lengths(L, L0))
        sig = length_sigma(m, obs.sigma_px, i=i, j=j, one_point=self.one_point) / L0
        return VisibleStrain("ok", "", e, sig, L, L0)
