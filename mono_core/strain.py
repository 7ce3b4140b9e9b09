"""Strain from marker positions: the reference (tare) and visible (2D) strain, one-point or two-point.

Strain is a dimensionless fraction (0.002 = 0.2 %), ``length / reference_length - 1``
(``docs/conventions.md``). Lengths may be px (visible, mono) or mm (stereo): :class:`Tare` is unit-free.

- Two-point: the distance between the two chosen markers in the same frame.
- One-point (the paper's one-end-fixed test): the first chosen marker is treated as fixed at its tare position;
  the length is from that tare position to the second marker's current position. Only the second marker's
  localisation noise enters, but motion of the first marker is (wrongly) read as strain: use it only when that
  end is clamped.

Shared by mono and stereo (one place for each rule):

- :func:`check_tare`: are the tare frames steady? Their lengths must agree within their own propagated
  noise (a chi-square of the scatter and a trend test, both at :data:`TARE_N_SIGMA`); one outlying frame
  (a highlight) is dropped; when the frames drift (a load starting during the tare) the longest steady run of
  first frames (at least half of them) is the reference, else the tare is not taken and collection goes on.
- :func:`plausibility_reason`: a strain outside :data:`PLAUSIBLE_STRAIN` is not physically possible for a
  suture; it means a wrong reference (a given length that disagrees with the measured one) or misidentified
  markers, and is reported as such, never as a strain.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ._checks import check_positive
from .errors import InputError
from .stats import chi2_isf, ndtr  # not scipy.special: importing it costs 0.5-1 s at every start

log = logging.getLogger(__name__)

#: Physically possible strain of a suture, (most compressive, most tensile), fractions: a thread does not
#: shorten under load (it goes slack), and sutures break at ~15-40 % elongation. Outside it a strain means a
#: wrong reference or misidentified markers (:func:`plausibility_reason`); ``--plausible-strain`` changes it.
PLAUSIBLE_STRAIN = (-0.05, 0.30)

#: Two-sided normal level of the tare steadiness tests (:func:`check_tare`): each test wrongly rejects a
#: steady tare with probability 4.7e-4 when the frames' sigmas are honest.
TARE_N_SIGMA = 3.5

_CHI2_CACHE: dict[tuple[int, float], float] = {}


def chi2_limit(dof: int, n_sigma: float) -> float:
    """Chi-square quantile (``dof`` degrees of freedom) with the two-sided tail probability of ``n_sigma``
    for a normal variable (e.g. 3.5 sigma: 4.65e-4)."""
    key = (int(dof), float(n_sigma))
    if key not in _CHI2_CACHE:
        _CHI2_CACHE[key] = chi2_isf(2.0 * ndtr(-key[1]), key[0])
    return _CHI2_CACHE[key]


def _pct(fraction: float) -> str:
    return f"{100.0 * fraction:+.3g} %"


def plausibility_reason(strain: float, *, length: float, reference: float, unit: str, given: bool,
                        window: tuple[float, float] = PLAUSIBLE_STRAIN) -> str | None:
    """Why ``strain`` (fraction) cannot be a suture's strain, or None when it is inside ``window``.

    Parameters
    ----------
    strain : float
        ``length / reference - 1`` or a fitted equivalent (fraction); NaN is implausible.
    length, reference : float
        The measured length and its reference (``unit``), named in the reason.
    unit : str
        ``"mm"`` or ``"px"``.
    given : bool
        The reference was given (a known length) rather than taken from tare frames: the reason then says to
        check it.
    window : (float, float)
        ``(lo, hi)``, fractions.
    """
    lo, hi = window
    if lo <= strain <= hi:
        return None
    span = f"outside the plausible {_pct(lo)} .. {_pct(hi)}"
    what = f"strain {strain:+.4g} ({100.0 * strain:+.4g} %)" if math.isfinite(strain) else f"strain {strain}"
    if given:
        return (f"the given reference length {reference:.6g} {unit} disagrees with the measured length "
                f"{length:.6g} {unit}: {what} is {span}; check the reference length (and the markers it spans)")
    return (f"{what} (length {length:.6g} {unit} against the tare reference {reference:.6g} {unit}) is {span}: "
            "markers misidentified, or the suture re-marked? re-tare")


def check_strain_window(window: tuple[float, float]) -> tuple[float, float]:
    """``(lo, hi)`` as floats, or InputError unless ``-1 < lo < 0 < hi`` (fractions, finite)."""
    try:
        lo, hi = (float(v) for v in window)
    except (TypeError, ValueError):
        raise InputError(f"plausible strain window must be two numbers (lo, hi), got {window!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and -1.0 < lo < 0.0 < hi):
        raise InputError(f"plausible strain window must have -1 < lo < 0 < hi (fractions), got {window!r}")
    return lo, hi


def check_marker_pair(markers, *, name: str = "markers") -> tuple[int, int]:
    """Two different marker indices ``>= 0`` as ``(min, max)``, or InputError naming ``name``."""
    if (isinstance(markers, (str, bytes)) or not hasattr(markers, "__len__") or len(markers) != 2
            or any(isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 0 for m in markers)
            or markers[0] == markers[1]):
        raise InputError(f"{name} must be two different marker indices >= 0, got {markers!r}")
    return int(min(markers)), int(max(markers))


@dataclass(frozen=True)
class TareCheck:
    """The verdict of :func:`check_tare`.

    Attributes
    ----------
    steady : bool
        True when a reference may be taken (from the ``keep`` frames).
    keep : (N,) bool
        The frames to take it from (all False when not steady).
    reason : str
        What was dropped or why the tare is not steady; empty when every frame agrees.
    """

    steady: bool
    keep: NDArray[np.bool_]
    reason: str = ""


def _prefix_stats(x: NDArray[np.float64], s: NDArray[np.float64]):
    """For every run of first frames ``x[:k]``: chi-square of the scatter around the weighted mean (``k - 1``
    dof) and the trend's z-score (weighted regression on the frame order), from cumulative sums."""
    w = 1.0 / s ** 2
    c = x - x[0]                 # centred: no cancellation in the sums
    i = np.arange(len(x), dtype=np.float64)
    W, WX, WXX = np.cumsum(w), np.cumsum(w * c), np.cumsum(w * c * c)
    WI, WII, WIX = np.cumsum(w * i), np.cumsum(w * i * i), np.cumsum(w * i * c)
    chi2 = np.maximum(WXX - WX * WX / W, 0.0)
    sii = WII - WI * WI / W
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(sii > 0, (WIX - WI * WX / W) / np.sqrt(np.where(sii > 0, sii, 1.0)), 0.0)
    return chi2, z


def check_tare(lengths: NDArray[np.float64], sigmas: NDArray[np.float64], *, n_sigma: float = TARE_N_SIGMA,
               unit: str = "") -> TareCheck:
    """Are the tare frames steady, i.e. do their lengths agree within their own noise?

    Two tests at a two-sided normal level: the chi-square of the scatter about the weighted mean below its
    quantile (``N - 1`` dof), and no trend (the slope of a weighted regression on the frame order within that
    many sigma of its own sigma): a load starting during the tare is a trend. In this order:

    1. One outlying frame (a highlight, a mislocalised marker: the largest leave-one-out residual beyond
       ``n_sigma`` of its combined sigma) is dropped when the others are then steady at the stricter
       ``n_sigma - 1`` (so that the end of a ramp is not taken for one outlier).
    2. All frames steady at ``n_sigma``: the reference is their mean.
    3. Otherwise the longest run of first frames steady at ``n_sigma - 1`` (at least half of them, and 5) is the
       reference: the frames before a load started. The stricter level and the five frames keep the start of a
       slow ramp out of a short run, where the tests have little power (a ramp of 2.5 sigma per frame hides in
       3 frames, not in 5: trend 7.9 sigma).
    4. Otherwise the tare is not steady.

    Parameters
    ----------
    lengths : (N,) float
        Each tare frame's length (any unit).
    sigmas : (N,) float
        Each one's propagated 1-sigma (same unit), > 0.
    n_sigma : float
        Two-sided normal level of the tests (:data:`TARE_N_SIGMA`).
    unit : str
        For the reason.

    Returns
    -------
    TareCheck
    """
    x = np.asarray(lengths, dtype=np.float64)
    s = np.asarray(sigmas, dtype=np.float64)
    n = len(x)
    if s.shape != x.shape or not (np.all(np.isfinite(x)) and np.all(s > 0) and np.all(np.isfinite(s))):
        raise InputError(f"check_tare: lengths and sigmas must be finite, sigmas > 0, same shape; got {x.shape}, "
                         f"{s.shape}")
    keep = np.ones(n, dtype=bool)
    if n < 2:
        return TareCheck(True, keep)
    strict = n_sigma - 1.0
    if n >= 4:
        w = 1.0 / s ** 2
        rest = w.sum() - w
        m_loo = ((w * x).sum() - w * x) / rest
        z = (x - m_loo) / np.sqrt(s ** 2 + 1.0 / rest)
        k = int(np.argmax(np.abs(z)))
        others = np.flatnonzero(np.arange(n) != k)
        if abs(z[k]) > n_sigma and _steady_runs(x[others], s[others], strict)[-1]:
            keep[k] = False
            return TareCheck(True, keep, f"tare frame {k + 1}/{n} dropped (length off by {x[k] - m_loo[k]:+.3g}"
                                         f"{' ' + unit if unit else ''}, {z[k]:+.1f} sigma)")
    if _steady_runs(x, s, n_sigma)[-1]:
        return TareCheck(True, keep)
    chi2, zt = _prefix_stats(x, s)
    spread = float(np.ptp(x) / np.mean(x))
    slope = float(np.polyfit(np.arange(n), x, 1)[0] / np.mean(x))
    why = (f"lengths spread {100 * spread:.3g} % (chi-square {chi2[-1]:.1f} vs {chi2_limit(n - 1, n_sigma):.1f} at "
           f"{n - 1} dof; trend {100 * slope:+.2g} % per frame, {zt[-1]:+.1f} sigma)")
    min_k = max(5, math.ceil(n / 2))
    good = np.flatnonzero(_steady_runs(x, s, strict)[min_k - 1:-1])
    if len(good):
        k = int(good[-1]) + min_k              # frames in the steady run
        keep[k:] = False
        return TareCheck(True, keep, f"tare frames after {k} of {n} drift ({why}: a load starting during the "
                                     f"tare?): reference from the first {k}")
    return TareCheck(False, np.zeros(n, dtype=bool), f"tare not steady: {why}")


def _steady_runs(x: NDArray[np.float64], s: NDArray[np.float64], n_sigma: float) -> NDArray[np.bool_]:
    """For every run of first frames ``x[:k]``: steady at ``n_sigma`` (chi-square and trend, see :func:`check_tare`)."""
    chi2, zt = _prefix_stats(x, s)
    lim = np.array([chi2_limit(d, n_sigma) if d else np.inf for d in range(len(x))])
    return (chi2 <= lim) & (np.abs(zt) <= n_sigma)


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


def retake_on_new_identities(*, given_reference: bool, auto_retare: bool) -> bool:
    """The rule of mono and stereo when the tracker re-assigns marker identities (a new ``epoch``) and the new
    markers cannot be matched to the old ones: the reference no longer applies. True: take it again at once (a
    given length applies again; ``auto_retare`` collects a new tare from the next frames); False: frames are
    ``lost`` with :func:`identities_changed_reason` until a tare request, because the suture may be loaded by
    then and a strain relative to that state would be shown as the strain (``docs/conventions.md``)."""
    return bool(given_reference or auto_retare)


def identities_changed_reason(t_s: float | None = None) -> str:
    """The reason of the frames ``lost`` after new marker identities without a re-tare (see
    :func:`retake_on_new_identities`); ``t_s``: when it happened, if known."""
    at = "" if t_s is None else f" at t = {t_s:.3f} s"
    return (f"marker identities changed{at} (re-acquisition): the tare reference no longer applies; tare again to "
            "measure")


class Tare:
    """The reference length: the mean over the first ``n_frames`` steady usable frames, or a given length.

    The reference of the mono meter (:class:`VisibleStrainMeter`, px): one length (and anchor). The stereo estimator
    does not use it: its reference is one abscissa per marker identity (so that any two matched markers measure),
    taken robustly per (frame, marker), re-matched in 3D when the identities change, tested for a regular spacing,
    and a curved thread's arc lengths (``stereo.estimator``, ``stereo.curve.CurveReference``): what a single length
    cannot hold. What the two share lives here: the steadiness test (:func:`check_tare`), the rule on new marker
    identities (:func:`retake_on_new_identities`, :func:`identities_changed_reason`), the plausibility of a strain
    (:func:`plausibility_reason`), and a tare request's meaning (``tare()`` of either: a new reference from the next
    frames, a given length dropped). For one-point tracking an *anchor* (the fixed marker's position, any dimension)
    is averaged over the same frames. When the frames' sigmas are given (:meth:`add`), the tare must be steady
    (:func:`check_tare`): one outlying frame is dropped, a drift keeps only the frames before it, and a tare that is
    not steady is not taken: the oldest frame is dropped and collection goes on (:attr:`note` says why).

    Parameters
    ----------
    n_frames : int
        Frames to average (>= 1). Ignored when ``reference_length`` is given.
    reference_length : float, optional
        A known reference length (same unit as the lengths fed in); then no frames are collected. One-point
        tracking still collects its anchor over ``n_frames`` frames.
    unit : str
        Unit of the lengths, for :attr:`note`.

    Examples
    --------
    >>> t = Tare(n_frames=2)
    >>> t.add(100.0), t.add(102.0)
    (False, True)
    >>> t.reference_length
    101.0
    """

    def __init__(self, *, n_frames: int = 10, reference_length: float | None = None, unit: str = "") -> None:
        check_positive(n_frames, name="n_frames", integer=True, minimum=1, inclusive=True)
        check_positive(reference_length, name="reference_length", allow_none=True)
        self.n_frames = int(n_frames)
        self.unit = unit
        self._given = None if reference_length is None else float(reference_length)
        self.reset()

    def reset(self, *, keep_given: bool = True) -> None:
        """Forget the collected frames; a given reference length is kept unless ``keep_given`` is false (then the
        reference is collected from the next frames)."""
        if not keep_given:
            self._given = None
        self._lengths: list[float] = []
        self._sigmas: list[float | None] = []
        self._anchors: list[NDArray[np.float64]] = []
        self._anchor: NDArray[np.float64] | None = None
        self._ref: float | None = self._given
        self.note = ""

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

    def add(self, length: float, anchor: NDArray[np.float64] | None = None, *, sigma: float | None = None) -> bool:
        """Feed one usable frame's length (and anchor, and the length's 1-sigma: then the tare is checked for
        steadiness). Returns :meth:`ready` (for the anchor if one is given)."""
        if not (np.isfinite(length) and length > 0):
            raise InputError(f"length must be a finite number > 0, got {length!r}")
        if sigma is not None and not (np.isfinite(sigma) and sigma > 0):
            raise InputError(f"sigma must be a finite number > 0, got {sigma!r}")
        need_anchor = anchor is not None
        if self.ready(need_anchor=need_anchor):
            return True
        if self._given is None:
            self._lengths.append(float(length))
            self._sigmas.append(None if sigma is None else float(sigma))
        if anchor is not None:
            self._anchors.append(np.asarray(anchor, dtype=np.float64).copy())
        if self.n_collected < self.n_frames:
            return False
        keep = np.ones(self.n_collected, dtype=bool)
        if self._given is None:
            if all(v is not None for v in self._sigmas):
                chk = check_tare(np.asarray(self._lengths), np.asarray(self._sigmas, dtype=np.float64),
                                 unit=self.unit)
                self.note = chk.reason
                if not chk.steady:  # collect on: the oldest frame makes room for the next
                    log.debug("%s; collecting again", chk.reason)
                    del self._lengths[0], self._sigmas[0]
                    if self._anchors:
                        del self._anchors[0]
                    return False
                keep = chk.keep
            self._ref = float(np.mean(np.asarray(self._lengths)[keep]))
        if self._anchors:
            self._anchor = np.mean(np.asarray(self._anchors)[keep], axis=0)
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
    plausible_strain : (float, float), optional
        With a given reference: a strain outside this window (fractions) is ``lost`` with the reason
        (:func:`plausibility_reason`: the reference disagrees with the measured length), never ``ok``. Not applied
        to a tare reference: a visible strain also holds the foreshortening of a suture turning out of the
        image plane, which can be large.
    reference_source : str
        Where a given reference comes from, for that reason (e.g. ``"40 mm at 60 mm"``).

    Notes
    -----
    When the tracker re-assigns marker identities (``obs.epoch`` changes) a tare reference no longer applies
    (:func:`retake_on_new_identities`, the stereo estimator's rule too): with ``auto_retare`` it is re-collected
    (status ``tare``), a given reference length applies again; otherwise the meter reports ``lost`` with the
    reason until :meth:`tare` (the suture may be loaded by then: a strain relative to that state would be shown
    as the strain). :meth:`tare` (a tare request) collects a new reference from the next frames, a given length
    dropped, as ``StereoStrainEstimator.tare``. The reference itself: :attr:`reference` (a :class:`Tare`).
    """

    def __init__(self, *, marker_ids: tuple[int, int] | None = None, one_point: bool = False,
                 tare_frames: int = 10, reference_length_px: float | None = None,
                 auto_retare: bool = False, plausible_strain: tuple[float, float] | None = None,
                 reference_source: str = "") -> None:
        if marker_ids is not None and (len(marker_ids) != 2 or marker_ids[0] == marker_ids[1]
                                       or min(marker_ids) < 0):
            raise InputError(f"marker_ids must be two different ids >= 0, got {marker_ids!r}")
        self.one_point = bool(one_point)
        self._ids_given = None if marker_ids is None else (int(marker_ids[0]), int(marker_ids[1]))
        self.reference = Tare(n_frames=tare_frames, reference_length=reference_length_px, unit="px")
        self.plausible_strain = None if plausible_strain is None else check_strain_window(plausible_strain)
        self.reference_source = reference_source
        self._ids: tuple[int, int] | None = self._ids_given
        self._epoch: int | None = None
        self._given = reference_length_px is not None
        self.auto_retare = bool(auto_retare)
        self._retare_needed: str | None = None

    def tare(self) -> None:
        """A tare request: collect a new reference from the next usable frames (a given length is dropped)."""
        self.reference.reset(keep_given=False)
        self._given = False
        self._ids = self._ids_given
        self._retare_needed = None

    def update(self, obs) -> VisibleStrain:  # obs: MonoObservation (no import cycle)
        """Visible strain of one observation."""
        if obs.status != "ok":
            return VisibleStrain(obs.status, obs.reason or obs.status)
        if len(getattr(obs, "centreline_px", ())):  # a curved thread (mono_core.curve): its image chord is no strain
            return VisibleStrain("slack", "suture not straight (followed as a curve): the single-camera visible "
                                 "strain is a chord between markers, not the thread's strain (stereo measures its "
                                 "arc length)")
        if self._epoch is not None and obs.epoch != self._epoch:
            self.reference.reset()  # a given length is kept
            self._ids = self._ids_given
            if retake_on_new_identities(given_reference=self._given, auto_retare=self.auto_retare):
                log.info("marker identities re-assigned (epoch %s -> %s): reference restarted", self._epoch, obs.epoch)
            else:
                self._retare_needed = identities_changed_reason()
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
        note = ""
        if not self.reference.ready(need_anchor=self.one_point):
            ok = self.reference.add(visible_length(m, i=i, j=j), anchor=m[i] if self.one_point else None,
                               sigma=length_sigma(m, obs.sigma_px, i=i, j=j))
            note = self.reference.note
            if not ok:
                collecting = f"collecting reference {self.reference.n_collected}/{self.reference.n_frames}"
                return VisibleStrain("tare", f"{collecting}; {note}; collecting again" if note else collecting)
        anchor = self.reference.anchor if self.one_point else None
        L = visible_length(m, i=i, j=j, anchor_px=anchor)
        L0 = self.reference.reference_length
        assert L0 is not None
        e = float(strain_from_lengths(L, L0))
        if self._given and self.plausible_strain is not None:
            bad = plausibility_reason(e, length=L, reference=L0, unit="px", given=True, window=self.plausible_strain)
            if bad is not None:
                if self.reference_source:
                    bad += f" ({self.reference_source})"
                return VisibleStrain("lost", bad, length_px=L, reference_length_px=L0)
        sig = length_sigma(m, obs.sigma_px, i=i, j=j, one_point=self.one_point) / L0
        return VisibleStrain("ok", note, e, sig, L, L0)
