"""Per-camera suture tracker: acquisition (channel, Sobel/Hough line, profile, NCC markers, sub-pixel) on the
first frame and after a loss; frame-to-frame tracking in predicted search windows otherwise.

All geometry in image px (``docs/conventions.md``). Expected failures are statuses with a reason
(``lost``, ``slack``); bad input and bad configuration raise :class:`~mono_core.errors.InputError`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from . import _kernels
from . import curve as _curve
from ._checks import check_image, check_positive
from .channel import ChannelChoice, choose_channel, choose_marker_channel
from .errors import InputError
from .line import LineFit, hough_candidates, refine_line, image_extent
from .lattice import assign_lattice, fit_lattice
from .markers import (SUBPIXEL_METHODS, dark_runs, dip_template, dip_templates, local_maxima, ncc, ncc_at,
                      profile_noise, subpixel_centroid, subpixel_fit, subpixel_quadratic5)
from .noise import BurstScale, ExcessNoise
from .profile import (Centreline, kernel_line_args, line_profile, profile_lines, s_range_in_image, sample_strip,
                      weighted_profile)

log = logging.getLogger(__name__)

_TRACK_MIN_INLIERS = 0.6  # fewest cross-sections (fraction) whose centre agrees with the tracking refit
_SATURATED = 252  # grey level from which a pixel is taken as clipped (glare)


def _gate_reason(code: int, value: float, value2: float, cfg: TrackerConfig, depth_min: float) -> str:
    """The reason of a per-marker gate code (:func:`mono_core._kernels.gate_markers`)."""
    if code == 1:
        return "no dip fit"
    if code == 2:
        return f"correlation {value:.2f} < {cfg.ncc_min}"
    if code == 3:
        return f"dip depth {value:.0f} < {depth_min:.0f} grey levels"
    if code == 4:
        return f"dip depth {value:.2f}x its own"
    if code == 5:
        return f"band length {value:.2f}x its own"
    if code == 6:
        return f"fit residual {value:.1f}x its own"
    if code == 7:
        return f"glare: {int(value)} clipped px"
    if code == 8:
        return f"jumped {value:+.1f} px against the other markers"
    if code == 9:
        return f"marker gap changed by {value:.1%} in one frame (jump?)"
    return f"coming back {value:+.1f} px off the lattice of the others (> {value2:.1f})"


def _uniform_frame(img: NDArray[np.uint8]) -> str:
    """Why a frame cannot hold a suture (black, saturated, uniform), from a sparse grid of its pixels; "" when
    it can."""
    h, w = img.shape[:2]
    sub = img[:: max(1, h // 48), :: max(1, w // 48)]
    lo, hi = int(sub.min()), int(sub.max())
    if hi - lo > 4:
        return ""
    what = "black" if hi <= 8 else "saturated" if lo >= 247 else f"uniform (grey {lo}..{hi})"
    return f"frame is {what}: no suture can be seen"


@dataclass(frozen=True)
class TrackerConfig:
    """Options of :class:`SutureTracker` (all lengths in image px).

    Attributes
    ----------
    profile_half_width : int or None
        ``N``: the profile averages ``2 N + 1`` lines 1 px apart across the thread. None: lines 1 px apart
        weighted by their distance inside the measured thread edges (:func:`mono_core.profile.profile_lines`:
        a line starts to count 1.6 px inside and counts fully from 2.6 px), following the width while tracking
        (it changes with the depth); the glare count and the view margin use ``floor(width / 2 - 1.6)`` lines
        (with 0.2 px hysteresis).
    marker_length_px : float or None
        Marker length along the thread; None: measured at acquisition from the profile's dark runs.
    template_blur_px : float
        Gaussian blur (sigma, px) of the box template used for the correlation.
    marker_indices : (int, int) or None
        Marker identities ``(I, J)`` (0-based, in suture order) that must be seen for status ``ok``; the strain
        stage measures between them. None: all markers found at acquisition are required.
    subpixel : str
        ``"fit"`` (default: least-squares shift of a blurred-box dip model, a matched filter),
        ``"centroid"`` (background-subtracted centroid of the dip) or ``"quadratic5"`` (the paper's eq. 3 on
        the correlation peak). ``sigma_px`` is the fit's noise propagation for all three (the fit is what
        ``quadratic5`` approximates; the centroid is noisier, see ``bench/bench_mono_localisation.py``).
    ncc_min : float
        Minimum correlation (eq. 2) for a marker.
    min_markers : int
        Fewest markers an acquisition must find (>= 3: then they must lie on the projective lattice of equally
        spaced markers, :func:`mono_core.lattice.assign_lattice`, which keeps a false marker - a highlight, a
        crossing vessel, a knot - from becoming an identity; 2 skips that check).
    min_track_markers : int
        Fewest markers a tracked frame must measure (the others are reported hidden, with their reason, and
        keep their identities); below it the frame is ``lost``.
    acquire_downsample : int
        Reduction factor of the Sobel/Hough stage.
    search_px : float
        Tracking search radius for the line offset and each marker's motion between frames.
    max_spacing_change : float
        Largest relative change of any marker gap between frames before the track is declared ``lost``
        (an abrupt jump or a mismatch); a fraction.
    slack_sag_px : float
        A centreline whose quadratic sagitta over the thread (seen at acquisition) exceeds this is ``slack``.
        Lens distortion bends the image of a straight thread too (3.7 px over ~1000 px at k1 = -0.12 in the
        ``rigid`` preset), hence the default of 6 px; a slack suture sags by millimetres.
    reassign_after : int
        After a loss, a re-acquisition whose markers cannot be matched to the track's identities (a different
        count, and no match of their positions to where the markers were) is ``lost`` - until this many
        consecutive ones agree on the new count; then identities are re-assigned from scratch (``epoch`` + 1,
        with the reason: consumers re-tare).
    reidentify_frames : int
        After a loss of at most this many frames, re-acquired markers take the identities of the markers they
        are found at (within a quarter of a marker gap of their last position), whatever their count.
    gate_depth_ratio, gate_length_change, gate_sigma_ratio : float
        Per-marker gate while tracking (relative to the marker's own running values, each divided by the median
        of the frame's ratios so that an exposure step or a blur of the whole frame passes): a dip whose depth
        changed by more than this factor, whose band length changed by more than this fraction, or whose fit
        residual sigma grew by more than this factor is dropped for the frame and named (``rejected_ids``).
    noise_window : int
        Frames of the sliding window over which the excess localisation noise (what the dip fit's noise
        propagation misses: clutter, blur, compression) is estimated from the markers' frame-to-frame jitter
        about their lattice; 0 disables it.
    noise_scale_min : float
        The smallest factor (<= 1) by which the data (the same jitter) may shrink the propagated sigmas when the
        jitter is smaller (random looks: the spatial texture in the profile noise and the fit residual moves with
        the thread); 1 (default) disables it - see :data:`mono_core.noise.SCALE_MIN` for why.
    cross_sections : int
        Tracking: cross-sections of the thread (over the marker span, those on markers dropped) that refit the
        centreline each frame. The across-suture precision of the line (what fixes the 3D line in stereo)
        improves as 1/sqrt of their number; the cost grows linearly.
    burst_scale : bool
        Narrow the propagated sigmas of a frame whose sigmas are inflated above the track's sharp level (motion
        blur) to what the markers' scatter about their lattice allows (:class:`mono_core.noise.BurstScale`).
    curve : bool
        Follow a thread that is not straight as a curve (:mod:`mono_core.curve`: when the straight model is
        ``slack``, or the ridge continues curved beyond its ends at an acquisition); False: the straight model
        only (``slack`` when it does not fit).
    """

    profile_half_width: int | None = None
    marker_length_px: float | None = None
    template_blur_px: float = 1.0
    marker_indices: tuple[int, int] | None = None
    subpixel: str = "fit"
    ncc_min: float = 0.6
    min_markers: int = 3
    min_track_markers: int = 2
    acquire_downsample: int = 4
    search_px: float = 10.0
    max_spacing_change: float = 0.05
    slack_sag_px: float = 6.0
    reassign_after: int = 15
    cross_sections: int = 36
    reidentify_frames: int = 30
    gate_depth_ratio: float = 1.6
    gate_length_change: float = 0.25
    gate_sigma_ratio: float = 3.0
    noise_window: int = 60
    noise_scale_min: float = 1.0
    burst_scale: bool = True
    curve: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.curve, bool):
            raise InputError(f"TrackerConfig.curve must be True or False, got {self.curve!r}")
        if not isinstance(self.burst_scale, bool):
            raise InputError(f"TrackerConfig.burst_scale must be True or False, got {self.burst_scale!r}")
        check_positive(self.profile_half_width, name="TrackerConfig.profile_half_width", allow_none=True,
                       integer=True, inclusive=True)
        check_positive(self.marker_length_px, name="TrackerConfig.marker_length_px", allow_none=True,
                       minimum=1.0, inclusive=True)
        check_positive(self.template_blur_px, name="TrackerConfig.template_blur_px")
        if self.marker_indices is not None:
            mi = self.marker_indices
            if isinstance(mi, (list, np.ndarray)):
                mi = tuple(mi.tolist() if isinstance(mi, np.ndarray) else mi)
                object.__setattr__(self, "marker_indices", mi)
            if (not isinstance(mi, tuple) or len(mi) != 2
                    or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in mi)
                    or mi[0] < 0 or mi[1] <= mi[0]):
                raise InputError(f"TrackerConfig.marker_indices must be (I, J) with 0 <= I < J, got {mi!r}")
        if self.subpixel not in SUBPIXEL_METHODS:
            raise InputError(f"TrackerConfig.subpixel must be one of {SUBPIXEL_METHODS}, got {self.subpixel!r}")
        check_positive(self.ncc_min, name="TrackerConfig.ncc_min")
        if self.ncc_min >= 1.0:
            raise InputError(f"TrackerConfig.ncc_min must be < 1, got {self.ncc_min!r}")
        check_positive(self.min_markers, name="TrackerConfig.min_markers", integer=True, minimum=2, inclusive=True)
        check_positive(self.acquire_downsample, name="TrackerConfig.acquire_downsample", integer=True,
                       minimum=1, inclusive=True)
        check_positive(self.search_px, name="TrackerConfig.search_px", minimum=2.0, inclusive=True)
        check_positive(self.max_spacing_change, name="TrackerConfig.max_spacing_change")
        check_positive(self.slack_sag_px, name="TrackerConfig.slack_sag_px")
        check_positive(self.reassign_after, name="TrackerConfig.reassign_after", integer=True, minimum=1,
                       inclusive=True)
        check_positive(self.cross_sections, name="TrackerConfig.cross_sections", integer=True, minimum=12,
                       inclusive=True)
        check_positive(self.min_track_markers, name="TrackerConfig.min_track_markers", integer=True, minimum=2,
                       inclusive=True)
        check_positive(self.reidentify_frames, name="TrackerConfig.reidentify_frames", integer=True, minimum=0,
                       inclusive=True)
        check_positive(self.gate_depth_ratio, name="TrackerConfig.gate_depth_ratio", minimum=1.0)
        check_positive(self.gate_length_change, name="TrackerConfig.gate_length_change")
        check_positive(self.gate_sigma_ratio, name="TrackerConfig.gate_sigma_ratio", minimum=1.0)
        check_positive(self.noise_window, name="TrackerConfig.noise_window", integer=True, minimum=0,
                       inclusive=True)
        check_positive(self.noise_scale_min, name="TrackerConfig.noise_scale_min", minimum=0.05, inclusive=True)
        if self.noise_scale_min > 1.0:
            raise InputError(f"TrackerConfig.noise_scale_min must be <= 1, got {self.noise_scale_min!r}")


_NAN3 = np.full(3, np.nan)
_NAN2 = np.full(2, np.nan)


@dataclass(frozen=True)
class MonoObservation:
    """What one camera sees of the suture in one frame (image px; see ``docs/conventions.md``).

    Attributes
    ----------
    status : str
        ``ok``, ``lost`` or ``slack``.
    reason : str
        Why, when not ``ok`` (empty otherwise).
    markers_px : (N, 2) float64
        Marker centres (x, y), ordered along the suture. On ``lost``: empty.
    marker_ids : (N,) int64
        Stable identities from acquisition on, increasing along the suture (consecutive markers differ by one;
        a gap is a marker not measured in this frame, see ``rejected_ids``).
    sigma_px : (N,) float64
        1-sigma along-line localisation uncertainty of each marker, px: the dip fit's noise propagation with
        the larger of the profile noise and the marker's own fit residual, times the data's factor when the
        markers' jitter is smaller than that (down to ``noise_scale_min``, off by default), with the
        data's excess in quadrature when it is larger (``excess_sigma_px``). Random error only: the image centre
        of a marker band differs from the projection of its 3D centre by a systematic ~0.01-0.02 px (lens
        distortion) and up to ~0.05-0.09 px (perspective, suture 15-45 deg out of the image plane).
    line_px : (3,) float64
        ``(a, b, c)``, ``a x + b y + c = 0``, ``a^2 + b^2 = 1``; NaN when no line.
    direction_px : (2,) float64
        Unit vector along the suture in marker order; NaN when no line.
    straightness_px : float
        RMS deviation of the thread centre from the straight line, px; NaN when no line.
    epoch : int
        Incremented whenever marker identities are (re)assigned from scratch; a consumer holding a reference
        (tare) must re-tare when it changes.
    channel : int
        Colour channel used (0, 1, 2 = B, G, R); -1 when none.
    marker_lengths_px : (N,) float64
        Fitted length of each marker band along the suture, px (the band runs from ``markers_px - L/2 d`` to
        ``markers_px + L/2 d``; ``markers_px`` is the centre of the band IN THE IMAGE). Under perspective the image
        centre of an oblique band is not the projection of its 3D centre; a stereo consumer corrects that with
        these lengths and the 3D line (``stereo.geometry.band_centre_correction``). Empty when unknown.
    width_px : float
        Width of the thread across the suture (median FWHM over the cross-sections between the markers), px;
        it scales as 1 / depth. NaN when unknown.
    rejected_ids : (K,) int64
        Identities of the track's markers NOT in ``marker_ids`` this frame (hidden by an instrument, out of the
        view, or dropped by the per-marker gate), increasing.
    rejected_reasons : tuple of str
        Why, one per ``rejected_ids`` entry (e.g. ``"out of view"``, ``"correlation 0.41 < 0.6"``,
        ``"glare: 12 saturated px"``).
    excess_sigma_px : float
        The excess localisation noise estimated from the data (sliding window, px), already in ``sigma_px``
        (in quadrature); NaN while not yet estimated.
    centreline_px : (K, 2) float64
        A curved thread (:mod:`mono_core.curve`): the knots of its image centreline, in marker order; the markers
        lie on it and ``line_px`` / ``direction_px`` are then their chord's. Empty for a straight thread.
    across_sigma_px : (N,) float64
        A curved thread: 1-sigma across-thread uncertainty of each marker's image point, px, from the scatter of
        the thread's ridge centres about the curve near it (:func:`mono_core.curve.across_sigma`; large where a
        vessel crosses the thread); NaN where unknown. Empty for a straight thread (its line's across precision
        is the stereo stage's ``perp_floor_px``).
    """

    status: str
    reason: str = ""
    markers_px: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 2)))
    marker_ids: NDArray[np.int64] = field(default_factory=lambda: np.empty(0, dtype=np.int64))
    sigma_px: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))
    line_px: NDArray[np.float64] = field(default_factory=lambda: _NAN3.copy())
    direction_px: NDArray[np.float64] = field(default_factory=lambda: _NAN2.copy())
    straightness_px: float = float("nan")
    epoch: int = 0
    channel: int = -1
    marker_lengths_px: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))
    width_px: float = float("nan")
    rejected_ids: NDArray[np.int64] = field(default_factory=lambda: np.empty(0, dtype=np.int64))
    rejected_reasons: tuple[str, ...] = ()
    excess_sigma_px: float = float("nan")
    centreline_px: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 2)))
    across_sigma_px: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))

    @property
    def ok(self) -> bool:
        """True when ``status == "ok"``."""
        return self.status == "ok"


@dataclass
class _Track:
    """Internal state of a track (mutable, private). Per-marker arrays are indexed by identity ``0..n-1``."""

    line_chan: ChannelChoice  # suture vs tissue (line refinement)
    chan: ChannelChoice  # markers vs thread (profile)
    fit: LineFit
    s_markers: NDArray[np.float64]  # arc parameters along fit.line (measured, or predicted when not seen)
    ids: NDArray[np.int64]
    length_px: float
    half_width: int
    template: NDArray[np.float64]
    velocity: NDArray[np.float64]  # s per frame
    lengths: NDArray[np.float64]  # per-marker length along the profile, px
    seen: NDArray[np.bool_] = None  # measured in the last frame
    depth_ref: NDArray[np.float64] = None  # running dip depth (NaN: unknown)
    sigma_ref: NDArray[np.float64] = None  # running propagated sigma (NaN: unknown)
    lat_resid: NDArray[np.float64] = None  # running residual about the lattice, px (lens distortion, ...)
    lat_c: float = 0.0  # perspective term of the last lattice fit (per identity step)
    strikes: NDArray[np.int64] = None  # consecutive frames dropped for not being like itself

    def __post_init__(self) -> None:
        n = self.s_markers.size
        if self.seen is None:
            self.seen = np.ones(n, dtype=bool)
        if self.depth_ref is None:
            self.depth_ref = np.full(n, np.nan)
        if self.sigma_ref is None:
            self.sigma_ref = np.full(n, np.nan)
        if self.lat_resid is None:
            self.lat_resid = np.zeros(n)


class SutureTracker:
    """Track the markers of one suture in one camera's frames.

    Markers hidden (an instrument, glare) or out of the view while tracking are reported in ``rejected_ids``
    with their reason; the others keep their identities, and a marker that comes back gets its own identity
    again (its position is predicted from the projective lattice of the visible markers,
    :mod:`mono_core.lattice`). ``sigma_px`` includes the excess noise estimated from the data
    (:mod:`mono_core.noise`).

    Parameters
    ----------
    config : TrackerConfig, optional

    Examples
    --------
    >>> trk = SutureTracker(TrackerConfig())              # doctest: +SKIP
    >>> obs = trk.update(frame_bgr)                       # doctest: +SKIP
    >>> obs.status, obs.markers_px                        # doctest: +SKIP
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        if config is None:
            config = TrackerConfig()
        if not isinstance(config, TrackerConfig):
            raise InputError(f"config must be a TrackerConfig, got {type(config).__name__}")
        self.config = config
        # per-marker templates and the band lengths they were made for (kept across resets: keyed by the lengths)
        self._tmpl_cache: tuple[NDArray[np.float64], NDArray[np.float64]] = (np.empty(0), np.empty((0, 0)))
        self.reset()

    def reset(self) -> None:
        """Forget the track, the marker count and the direction: the next frame is a fresh acquisition."""
        self._track: _Track | None = None
        self._last: _Track | None = None  # the last track, for re-identification after a loss
        self._last_frame = -1  # the frame of the last tracked observation
        self._n_expected: int | None = None
        self._direction: NDArray[np.float64] | None = None
        self._epoch = 0
        self._epoch_reason = ""
        self._shape: tuple[int, ...] | None = None
        self._recount: tuple[int, int] = (0, 0)  # (count seen, consecutive acquisitions with it)
        self._frame_no = 0
        self._recount_frame = -1  # the frame that last advanced the recount (one step per frame)
        self._noise = ExcessNoise(self.config.noise_window, scale_min=self.config.noise_scale_min)
        self._burst = BurstScale()
        self._curve = None  # a curved thread's mono_core.curve.CurveTracker

    # ------------------------------------------------------------------------------------------ public
    def update(self, image: NDArray[np.uint8]) -> MonoObservation:
        """Measure one frame.

        Parameters
        ----------
        image : (H, W) uint8 grey or (H, W, 3) uint8 BGR
            The same size for every frame (a change of size resets the tracker).

        Returns
        -------
        MonoObservation
            A frame that cannot hold a suture (uniform: black, saturated, one grey level) is ``lost`` with that
            reason and leaves the track as it was.

        Raises
        ------
        InputError
            ``image`` is not a uint8 (H, W) / (H, W, 3) array.
        """
        img = check_image(image)
        if self._shape is not None and img.shape != self._shape:
            log.info("image shape changed %s -> %s: resetting the tracker", self._shape, img.shape)
            self.reset()
        self._shape = img.shape
        self._frame_no += 1
        if self._curve is not None:  # a curved thread (mono_core.curve)
            bad = _uniform_frame(img)
            if bad:  # nothing to see in this frame: the curve stays
                self._noise.break_sequence()
                self._burst.break_sequence()
                return self._lost(bad)
            return _curve.track_curve(self, img)
        if self._track is not None:
            obs = self._track_frame(img)
            if obs.status != "lost":
                self._last_frame = self._frame_no
                return obs if obs.status != "slack" else _curve.start_curve(self, img, obs, acquired=False)
            bad = _uniform_frame(img)
            if bad:  # nothing to see in this frame: the track stays, at rest
                self._noise.break_sequence()
                self._burst.break_sequence()
                self._track.velocity = np.zeros_like(self._track.velocity)
                return self._lost(bad)
            self._last = self._track
            self._track = None
            self._noise.break_sequence()
            self._burst.break_sequence()
            return obs
        bad = _uniform_frame(img)
        if bad:
            return self._lost(bad)
        obs = self._acquire(img)
        if obs.status != "lost":
            self._last_frame = self._frame_no
        return _curve.start_curve(self, img, obs, acquired=True)

    # ------------------------------------------------------------------------------------------ helpers
    def _templates(self, lengths: NDArray[np.float64], size: int) -> NDArray[np.float64]:
        """Per-marker templates, rebuilt only when a length changed by more than 1 %
        (:func:`mono_core._kernels.marker_templates`, which the compiled tracking step uses too)."""
        lengths = np.ascontiguousarray(lengths, dtype=np.float64)
        c_len, c_tmpl = self._tmpl_cache
        tmpl, rebuilt = _kernels.marker_templates(lengths, int(size), float(self.config.template_blur_px), c_len,
                                                  c_tmpl)
        if rebuilt:
            self._tmpl_cache = (lengths.copy(), tmpl)
        return tmpl

    def _half_width(self, width_px: float, current: int | None) -> int:
        """``N`` of the profile: the configured one, else the lines that stay 1.6 px (2 blur sigma) inside the
        thread edges, ``floor(width / 2 - 1.6)``; while tracking it changes only once that is 0.2 px past the
        next integer (hysteresis). :func:`mono_core._kernels.profile_half_width` (the tracking step's too)."""
        fixed = -1 if self.config.profile_half_width is None else int(self.config.profile_half_width)
        return int(_kernels.profile_half_width(float(width_px), -1 if current is None else int(current), fixed))

    def _lines(self, half_width: int, width_px: float | None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Cross offsets and weights of the marker profile's lines: with a configured ``profile_half_width``
        or without a width, the ``2 N + 1`` lines ``-N..N`` (``N = half_width``) at weight 1; else each line fades
        in with its distance inside the thread edges (:func:`mono_core.profile.profile_lines`): the lines next
        to the edges carry the tissue blurred in, which moves the marker centres slowly as the thread slides
        over it (docs/conditions.md, "The slow drift")."""
        if self.config.profile_half_width is not None or width_px is None or not math.isfinite(width_px):
            return profile_lines(0.0, half_width=int(half_width))
        return profile_lines(float(width_px))

    def _required(self, ids: NDArray[np.int64]) -> tuple[bool, str]:
        """Enough markers for an ``ok`` frame: the configured ``marker_indices``, else ``min_track_markers``."""
        mi = self.config.marker_indices
        if mi is None:
            if ids.size < self.config.min_track_markers:
                return False, f"{ids.size} marker(s) measured, need {self.config.min_track_markers}"
            return True, ""
        missing = sorted(set(mi) - set(int(i) for i in ids))
        if missing:
            return False, f"marker(s) {missing} not found"
        return True, ""

    def _lost(self, reason: str) -> MonoObservation:
        return MonoObservation("lost", reason, epoch=self._epoch)

    def _observation(self, trk: _Track, s_m: NDArray[np.float64], ids: NDArray[np.int64],
                     sigma: NDArray[np.float64], lengths: NDArray[np.float64],
                     rejected: dict[int, str] | None = None) -> MonoObservation:
        fit = trk.fit
        pts = fit.line.points(s_m)
        lp = fit.line.line_px()
        a, b = float(lp[0]), float(lp[1])
        dx, dy = fit.line.direction.tolist()
        u = np.array([b, -a] if b * dx - a * dy >= 0 else [-b, a])  # along the line, in the marker order
        status, reason = "ok", ""
        if fit.sag_px > self.config.slack_sag_px:
            status, reason = "slack", f"suture not straight: sag {fit.sag_px:.1f} px > {self.config.slack_sag_px} px"
        elif self._epoch_reason:
            reason, self._epoch_reason = self._epoch_reason, ""
        step = float(np.median(np.abs(trk.velocity[ids]))) if ids.size else 0.0  # 0 after an acquisition
        excess = self._noise.update(ids, s_m, sigma, step)
        scale = self._noise.scale
        if math.isfinite(scale) and scale < 1.0:  # the jitter is smaller than propagated (mono_core.noise)
            sigma = sigma * scale
        if self.config.burst_scale:  # sigmas inflated in this frame (blur) beyond the markers' scatter
            sigma = sigma * self._burst.factor(ids, s_m, sigma)
        if math.isfinite(excess) and excess > 0.0:
            sigma = np.hypot(sigma, excess)
        rej = rejected or {}
        r_ids = np.asarray(sorted(rej), dtype=np.int64)
        return MonoObservation(status, reason, pts, ids.astype(np.int64), sigma, lp, u,  # pts: a new float64 array
                               fit.straightness_px, self._epoch, trk.chan.index,
                               np.asarray(lengths, dtype=np.float64).copy(), float(fit.width_px),
                               r_ids, tuple(rej[int(k)] for k in r_ids), float(excess))

    def _measure_markers(self, img: NDArray[np.uint8], chan: ChannelChoice, line: Centreline,
                         s0: float, s1: float, half_width: int, length_px: float,
                         template: NDArray[np.float64], predicted: NDArray[np.float64] | None,
                         window: float, marker_lengths: NDArray[np.float64] | None = None,
                         width_px: float | None = None) -> tuple[NDArray[np.float64], ...] | str:
        """Profile along ``line`` over [s0, s1], NCC, peaks (near ``predicted`` if given), sub-pixel.

        The profile's lines: those of :meth:`_lines` (``width_px`` the thread's width).
        Returns (s_markers, sigma, ncc_peak, depth, marker_lengths) or a reason.
        """
        method = self.config.subpixel
        t_lines, w_lines = self._lines(half_width, width_px)
        if predicted is not None and method == "fit" and marker_lengths is not None:
            # tracking with the fit estimator, compiled (the same steps as below): the profile, the correlation
            # in each marker's search window with its own (perspective-foreshortened) template, the dip fit,
            # the profile noise and the sigma
            img3, ch, ox, oy, ux, uy, q0, q1, q2 = kernel_line_args(img, chan.index, line)
            ml = np.ascontiguousarray(marker_lengths, dtype=np.float64)
            code, s_m, sigma, rp, depth, lengths = _kernels.track_markers_fit(
                img3, ch, bool(chan.invert), ox, oy, ux, uy, q0, q1, q2, float(s0), float(s1), predicted,
                float(length_px), float(window), t_lines, w_lines, self._templates(ml, template.size), ml,
                float(self.config.template_blur_px))
            if code:
                return {5: "suture profile leaves the image", 6: "a marker is predicted outside the profile",
                        7: "cannot estimate the profile noise (too little thread between the markers)"}[code]
            return s_m, sigma, rp, depth, lengths
        s = np.arange(np.floor(s0), np.ceil(s1) + 1.0)
        prof = weighted_profile(img, chan.index, line, s, t_lines, w_lines, invert=chan.invert)
        if not np.isfinite(prof).all():
            good = np.isfinite(prof)
            if good.sum() < template.size + 8:
                return "suture profile leaves the image"
            # keep the finite middle run
            ii = np.flatnonzero(good)
            s, prof = s[ii[0]: ii[-1] + 1], prof[ii[0]: ii[-1] + 1]
            if not np.isfinite(prof).all():
                return "suture profile leaves the image"
        T2 = template.size // 2
        n_r = prof.size - template.size + 1
        start = None
        start_len = length_px if marker_lengths is None else marker_lengths
        if predicted is None:
            r = ncc(prof, template)
            if self.config.marker_length_px is None:
                # a longer template too: under perspective the near marker of an oblique suture can look nearly
                # twice as long as the median dark run (the far ones, shorter, still correlate well with the
                # median length); the best length per position wins
                best = np.full(prof.size, -np.inf)
                best[T2: T2 + n_r] = r
                best_len = np.full(prof.size, float(length_px))
                for f in (1.7,):
                    tm = dip_template(length_px * f, blur_sigma_px=self.config.template_blur_px)
                    rj = ncc(prof, tm)
                    if rj.size == 0:
                        continue
                    idx = np.arange(rj.size) + tm.size // 2
                    better = rj > best[idx]
                    best[idx[better]] = rj[better]
                    best_len[idx[better]] = length_px * f
                best = np.where(np.isfinite(best), best, -1.0)
                c_pk = local_maxima(best, min_value=self.config.ncc_min,
                                    min_separation=max(3, int(1.5 * length_px)))
                c_pk = c_pk[(c_pk - T2 >= 2) & (c_pk - T2 < n_r - 2)]
                peaks = c_pk - T2
                rp = best[c_pk]
                start_len = best_len[c_pk]
            else:
                peaks = local_maxima(r, min_value=self.config.ncc_min, min_separation=max(3, int(1.5 * length_px)))
                rp = r[peaks]
            if peaks.size == 0:
                return "no marker found along the suture"
        else:
            # tracking: the correlation only in each marker's search window
            p_idx = predicted - s[0]
            k_pred = np.rint(p_idx).astype(np.intp) - T2
            W = int(np.ceil(window))
            if k_pred.min() - W < 2 or k_pred.max() + W >= n_r - 2:
                return "a marker is predicted outside the profile"
            # one template per marker, with its own (perspective-foreshortened) length
            tmpl = (self._templates(marker_lengths, template.size) if marker_lengths is not None
                    else np.broadcast_to(template, (k_pred.size, template.size)))
            rw = ncc_at(prof, tmpl, k_pred[:, None] + np.arange(-W, W + 1)[None, :])
            j = np.argmax(rw, axis=1)
            peaks = k_pred - W + j
            rp = rw[np.arange(j.size), j]
            near = np.abs(p_idx - (peaks + T2)) <= 1.0
            start = np.where(near, p_idx, peaks + T2)
            if method == "quadratic5":
                k5 = peaks[:, None] + np.arange(-2, 3)[None, :]
                r = np.full(n_r, np.nan)
                r[k5] = ncc_at(prof, tmpl, k5)
        centres_idx = peaks + T2  # profile index of the dip centre
        blur = self.config.template_blur_px
        if start is None:
            start, iters = centres_idx.astype(np.float64), 3
        else:
            iters = 1 if near.all() else 2
        sub_f, depth, unit, lengths, resid = subpixel_fit(prof, start, length_px=start_len, blur_px=blur,
                                                          iterations=iters, return_residual=True)
        if method == "quadratic5":
            pos = subpixel_quadratic5(r, peaks) + T2
        elif method == "centroid":
            pos, _, _ = subpixel_centroid(prof, centres_idx.astype(np.float64), length_px=length_px)
        else:
            pos = sub_f
        pos = np.where(np.isfinite(depth), pos, np.nan)
        if predicted is None:
            # acquisition: a marker is a dip with light thread on BOTH sides (not the thread running into a dark
            # region: the black border of a shifted image, an instrument)
            light = float(np.median(prof))
            ok_pos = np.isfinite(pos) & np.isfinite(lengths)
            pp = np.where(ok_pos, pos, 0.0)
            off = 0.5 * np.where(ok_pos, lengths, 0.0) + 2.0 * blur + 2.0
            sides = []
            for sgn in (-1.0, 1.0):
                k = np.rint(pp[:, None] + sgn * (off[:, None] + np.arange(3)[None, :])).astype(np.intp)
                inside = (k >= 0) & (k < prof.size)
                v = np.where(inside, prof[np.clip(k, 0, prof.size - 1)], -np.inf)
                sides.append(np.median(v, axis=1))
            thread_both = np.minimum(sides[0], sides[1]) > light - 0.5 * np.where(np.isfinite(depth), depth, 0.0)
            depth = np.where(thread_both, depth, np.nan)
            pos = np.where(thread_both, pos, np.nan)
        hwin = int(np.ceil(length_px / 2 + 4))
        excl = np.zeros(prof.size, dtype=bool)  # samples within hwin of a (integer) dip centre
        for ck in centres_idx.tolist():
            excl[max(0, ck - hwin): ck + hwin + 1] = True
        noise = profile_noise(prof, exclude=excl)
        if not (np.isfinite(noise) and noise > 0):
            # without a noise estimate there is no honest sigma: not a measurement
            return "cannot estimate the profile noise (too little thread between the markers)"
        # honest sigma: the profile noise, or the marker's own fit residual when the model fits worse there
        # (clutter behind the thread edges, highlights, partial occlusion)
        # (model mismatch of a clean dip, e.g. its blur, leaves residuals up to ~1.5x the noise but no random
        # error: only larger residuals count)
        resid = np.where(np.isnan(resid), noise, resid)
        sigma = unit * np.where(resid > 1.5 * noise, resid, noise)
        return s[0] + pos, sigma, rp, depth, lengths

    # ------------------------------------------------------------------------------------------ acquisition
    def _acquire(self, img: NDArray[np.uint8]) -> MonoObservation:
        cfg = self.config
        h, w = img.shape[:2]
        cands = hough_candidates(img, downsample=cfg.acquire_downsample)
        if not cands:
            return self._lost("no line found (Sobel/Hough)")
        f = cfg.acquire_downsample
        reasons = []
        scored = []
        for line in cands[:6]:
            s_lo, s_hi = image_extent(line, w, h, margin_px=2.0)
            if not np.isfinite(s_lo) or s_hi - s_lo < 40:
                continue
            s = np.linspace(s_lo + 4, s_hi - 4, 32)
            ch = choose_channel(img, line, s, half_width_px=2.0 * f + 2)
            scored.append((ch.contrast, line, ch, s_lo, s_hi))
        scored.sort(key=lambda x: -x[0])
        for contrast, line, chan, s_lo, s_hi in scored[:4]:
            if contrast < 3.0:
                reasons.append(f"line contrast {contrast:.1f} < 3")
                break
            res = self._acquire_on(img, line, chan, s_lo, s_hi)
            if isinstance(res, MonoObservation):
                return res
            reasons.append(res)
        return self._lost("acquisition failed: " + ("; ".join(reasons[:3]) or "no usable line"))

    def _acquire_on(self, img: NDArray[np.uint8], line: Centreline, chan: ChannelChoice, s_lo: float,
                    s_hi: float) -> MonoObservation | str:
        cfg = self.config
        h, w = img.shape[:2]
        f = cfg.acquire_downsample
        s = np.arange(s_lo + 3, s_hi - 3, 3.0)
        # the thread may cover only part of the image line (oblique, foreshortened): inliers >= 20 % of it
        fit = refine_line(img, chan.index, chan.invert, line, s, search_px=3.0 * f + 4, min_inlier_frac=0.2)
        if isinstance(fit, str):
            return fit
        width = fit.width_px if np.isfinite(fit.width_px) else 4.0
        fit2 = refine_line(img, chan.index, chan.invert, fit.line, s, search_px=max(6.0, 1.5 * width + 4),
                           width_px=width, min_inlier_frac=0.2)
        if isinstance(fit2, str):
            return fit2
        fit = fit2
        width = fit.width_px if np.isfinite(fit.width_px) else width
        # only the thread core: lines within ~1.6 px (2 blur sigma) of the edges mix in the tissue behind
        half_width = self._half_width(width, None)
        # profile along the whole visible thread
        s = np.arange(np.floor(fit.s_lo), np.ceil(fit.s_hi) + 1.0)
        line_chan = chan
        chan = choose_marker_channel(img, fit.line, s, half_width=half_width)
        if chan is None:
            return "suture profile leaves the image"
        t_lines, w_lines = self._lines(half_width, width)
        prof = weighted_profile(img, chan.index, fit.line, s, t_lines, w_lines, invert=chan.invert)
        if cfg.marker_length_px is not None:
            length = float(cfg.marker_length_px)
        else:
            _, lens, light, dark = dark_runs(prof, 0, prof.size)
            lens = lens[lens >= 2.0]
            if lens.size == 0:
                return "no dark marker runs along the suture"
            length = float(np.median(lens))
        template = dip_template(length, blur_sigma_px=cfg.template_blur_px)
        res = self._measure_markers(img, chan, fit.line, fit.s_lo, fit.s_hi, half_width, length, template,
                                    None, 0.0, width_px=width)
        if isinstance(res, str):
            return res
        s_m, sigma, rp, depth, mlen = res
        ok = np.isfinite(s_m) & np.isfinite(depth)
        # a marker is a clear dip with thread on both sides
        ok &= depth > 0.5 * chan.contrast_grey
        ok &= mlen >= 2.0  # a band shorter than 2 px is clutter (and cannot be localised)
        if ok.sum() >= 2:
            # glare: a candidate with clipped pixels at it (more than the others: an over-exposed white thread
            # passes whole) is no identity (its position is biased)
            img3, ch, ox, oy, ux, uy, q0, q1, q2 = kernel_line_args(img, chan.index, fit.line)
            sat = _kernels.saturated_counts(img3, ch, ox, oy, ux, uy, q0, q1, q2, np.where(ok, s_m, np.nan),
                                            np.where(ok, mlen, 0.0), int(half_width), float(_SATURATED))
            base = float(np.median(sat[ok]))
            ok &= ~((sat >= 3) & (sat > 2.0 * base + 2.0))
        s_m, sigma, mlen, depth = s_m[ok], sigma[ok], mlen[ok], depth[ok]
        if s_m.size < cfg.min_markers:
            return f"found {s_m.size} marker(s), need {cfg.min_markers}"
        order = np.argsort(s_m)
        s_m, sigma, mlen, depth = s_m[order], sigma[order], mlen[order], depth[order]
        line_c = fit.line
        if self._direction is not None and line_c.direction @ self._direction < 0:
            # keep the acquired direction: flip the parametrisation s -> -s
            q0, q1, q2 = line_c.quad
            line_c = Centreline(line_c.origin_px, -line_c.direction, np.array([-q0, q1, -q2]))
            fit = LineFit(line_c, -fit.s_hi, -fit.s_lo, fit.width_px, fit.height, fit.straightness_px,
                          fit.sag_px, fit.inlier_frac)
            s_m, sigma, mlen, depth = -s_m[::-1], sigma[::-1], mlen[::-1], depth[::-1]
        rel, dropped = self._lattice_ids(s_m, mlen)
        if isinstance(rel, str):
            return rel
        keep = dropped
        s_m, sigma, mlen, depth = s_m[keep], sigma[keep], mlen[keep], depth[keep]
        span = int(rel[-1]) + 1
        offset = None
        why_new = ""
        if self._n_expected is not None:
            offset = 0 if span == self._n_expected else self._reidentify(fit, s_m, rel)
            if offset is None:
                seen, k = self._recount
                if self._recount_frame != self._frame_no or seen != span:  # several lines in one frame: one step
                    k = k + 1 if seen == span else 1
                self._recount = (span, k)
                self._recount_frame = self._frame_no
                if k < cfg.reassign_after:
                    return (f"found {span} markers, expected {self._n_expected}, and they are not where the "
                            f"track's markers were (re-acquisition {k}/{cfg.reassign_after})")
                why_new = (f"new marker identities: {span} markers seen in {k} re-acquisitions, the track had "
                           f"{self._n_expected}, and their positions do not match the track's; tare again")
                log.info("marker count changed %d -> %d for %d acquisitions: new identities", self._n_expected,
                         span, k)
                self._n_expected = None
        self._recount = (0, 0)
        if self._n_expected is None:
            self._n_expected = span
            self._direction = fit.line.direction.copy()
            self._epoch += 1
            self._epoch_reason = why_new
            self._noise.reset()
            self._burst.reset()
            offset = 0
        n_exp = self._n_expected
        ids = rel + offset
        inside = (ids >= 0) & (ids < n_exp)  # a marker beyond the track's identities never becomes one
        ids, s_m, sigma, mlen, depth = ids[inside], s_m[inside], sigma[inside], mlen[inside], depth[inside]
        if ids.size < 2:
            return f"only {ids.size} of the re-acquired markers match the track's identities"
        if cfg.marker_indices is not None and cfg.marker_indices[1] >= n_exp:
            return f"marker_indices {cfg.marker_indices} but only {n_exp} markers found"
        all_ids = np.arange(n_exp, dtype=np.int64)
        lat = fit_lattice(ids, s_m, weights=1.0 / sigma ** 2)
        s_all = lat(all_ids) if lat is not None else np.interp(all_ids, ids, s_m)
        s_all[ids] = s_m
        per_step = float(np.median(mlen / np.abs(lat.gap(ids)))) if lat is not None else 1.0
        lengths = (np.abs(lat.gap(all_ids)) * per_step if lat is not None else np.full(n_exp, float(length)))
        if self._last is not None and self._last.lengths.size == n_exp:
            lengths = self._last.lengths.copy()
        lengths[ids] = mlen
        seen = np.zeros(n_exp, dtype=bool)
        seen[ids] = True
        depth_ref = np.full(n_exp, np.nan)
        sigma_ref = np.full(n_exp, np.nan)
        depth_ref[ids], sigma_ref[ids] = depth, sigma
        lat_resid = np.zeros(n_exp)
        if lat is not None and ids.size >= 4:
            lat_resid[ids] = s_m - lat(ids)
        self._track = _Track(line_chan, chan, fit, s_all, all_ids, length, half_width, template, np.zeros(n_exp),
                             lengths, seen, depth_ref, sigma_ref, lat_resid, 0.0 if lat is None else lat.c)
        log.debug("acquired %d markers, channel %d invert %s width %.1f px length %.1f px", ids.size, chan.index,
                  chan.invert, width, length)
        rejected = {int(k): "not found at acquisition" for k in all_ids[~seen]}
        return self._observation(self._track, s_m, ids, sigma, mlen, rejected)

    def _lattice_ids(self, s_m: NDArray[np.float64], mlen: NDArray[np.float64],
                     ) -> tuple[NDArray[np.int64] | str, NDArray[np.bool_]]:
        """Relative identities (0 for the first kept) of acquired candidates and which are kept: on the
        projective lattice with a consistent band length per lattice step (a knot or a vessel is not a band of
        the thread's marking), or a reason. With ``min_markers`` 2: consecutive, unchecked."""
        n = s_m.size
        if self.config.min_markers < 3:
            return np.arange(n, dtype=np.int64), np.ones(n, dtype=bool)
        keep = np.ones(n, dtype=bool)
        for _ in range(2):
            asg = assign_lattice(s_m[keep], min_markers=self.config.min_markers)
            if isinstance(asg, str):
                return asg, keep
            idx = np.flatnonzero(keep)
            keep[idx[~asg.keep]] = False
            idx = idx[asg.keep]
            ratio = mlen[idx] / np.abs(asg.lattice.gap(asg.ids))
            odd = np.abs(ratio / np.median(ratio) - 1.0) > 0.35
            if not odd.any():
                return asg.ids, keep
            keep[idx[odd]] = False
            if keep.sum() < self.config.min_markers:
                return (f"marker candidates' band lengths are not consistent ({odd.sum()} of {idx.size} differ "
                        f"by > 35 % per lattice step)"), keep
        return "marker candidates not consistent with a lattice", keep

    def _reidentify(self, fit: LineFit, s_m: NDArray[np.float64], rel: NDArray[np.int64]) -> int | None:
        """The identity offset that puts re-acquired markers (relative identities ``rel``) within a quarter of
        a gap of where the last track's markers were, when the loss was short and that offset is unique."""
        last = self._last
        if last is None or self._frame_no - self._last_frame > self.config.reidentify_frames + 1:
            return None
        p = last.fit.line.points(last.s_markers)
        s_old = (p - fit.line.origin_px) @ fit.line.direction
        if s_old.size < 2 or np.any(np.diff(s_old) <= 0):
            return None
        gaps = np.diff(s_old)
        found = []
        for o in range(-int(rel[-1]), s_old.size):
            ids = rel + o
            m = (ids >= 0) & (ids < s_old.size)
            if m.sum() < min(2, rel.size):
                continue
            local = np.interp(ids[m], np.arange(gaps.size) + 0.5, gaps)
            if np.all(np.abs(s_m[m] - s_old[ids[m]]) < 0.25 * local):
                found.append(o)
        return found[0] if len(found) == 1 else None

    # ------------------------------------------------------------------------------------------ tracking
    def _track_frame(self, img: NDArray[np.uint8]) -> MonoObservation:
        cfg = self.config
        trk = self._track
        assert trk is not None  # internal invariant, not input validation
        L = trk.length_px
        W = cfg.search_px
        pred = trk.s_markers + trk.velocity
        if not trk.seen.all() and trk.seen.sum() >= 2:
            # markers not seen last frame: where the lattice of the others (and their own residual) puts them
            lat = fit_lattice(trk.ids[trk.seen], pred[trk.seen] - trk.lat_resid[trk.seen], c_prior=trk.lat_c)
            if lat is not None:
                hid = ~trk.seen
                pred[hid] = lat(trk.ids[hid]) + trk.lat_resid[hid]
        if np.any(np.diff(pred) <= 0):
            return self._lost("tracking: predicted markers out of order")
        # markers whose search window (and fit window) leaves the image are out of view
        h, w = img.shape[:2]
        in_view = self._in_view(trk, trk.fit.line, pred, trk.half_width, w, h)
        if in_view.sum() < 2:
            return self._lost(f"tracking: {int(in_view.sum())} marker(s) left in the view")
        iv = np.flatnonzero(in_view)
        pred_iv = pred[iv]
        pred_line = pred_iv
        if iv.size < pred.size:
            # markers out of view: the line from the whole visible thread, not only the span of the markers
            # still in view (two markers' span fixes the line's direction and bend poorly)
            R = math.ceil(W + (trk.fit.width_px if np.isfinite(trk.fit.width_px) else 4.0) / 2 + 4) + 2.0
            lo, hi = s_range_in_image(trk.fit.line.origin_px, trk.fit.line.direction, w, h, margin_px=R)
            if np.isfinite(lo) and hi - lo > 6.0 * L:
                pred_line = np.clip(pred, lo + 2.0 * L + 2.0, hi - 2.0 * L - 2.0)
        # the line (compiled, _kernels.track_line): cross-sections between the markers, across the marker span,
        # the refit, its offset must not jump; the thread width changes with the depth: it is followed
        # (smoothed over ~4 frames), and with it the lines of the profile (with hysteresis, so that the profile
        # does not flip between two widths)
        width = trk.fit.width_px if np.isfinite(trk.fit.width_px) else 4.0
        fixed = -1 if cfg.profile_half_width is None else int(cfg.profile_half_width)
        img3, ch, ox, oy, ux, uy, q0, q1, q2 = kernel_line_args(img, trk.line_chan.index, trk.fit.line)
        code, value, quad, height, straight, frac, width, half_width, sag = _kernels.track_line(
            img3, ch, bool(trk.line_chan.invert), ox, oy, ux, uy, q0, q1, q2, pred_line, float(L),
            cfg.cross_sections, float(cfg.search_px), float(width), int(trk.half_width), fixed, float(trk.fit.s_lo),
            float(trk.fit.s_hi), _TRACK_MIN_INLIERS)
        if code:
            return self._lost("tracking: " + (
                "search strip too narrow", "no suture ridge in the search strip",
                f"suture centre not consistent along the line (inliers {value:.0%} < {_TRACK_MIN_INLIERS:.0%})",
                f"line moved {value:.1f} px > search_px {cfg.search_px}")[code - 1])
        line = trk.fit.line
        fit = LineFit(Centreline(line.origin_px, line.direction, quad), trk.fit.s_lo, trk.fit.s_hi, float(width),
                      float(height), float(straight), float(sag), float(frac))
        step = self._measure_step(img, trk, fit.line, pred, in_view, half_width)
        n_acc = 0 if isinstance(step, str) else int(step[3].sum())
        moved = 0.0  # how far pred was moved from the constant-velocity prediction
        if n_acc < max(cfg.min_track_markers, (iv.size + 1) // 2):
            # most markers are not where the constant-velocity prediction puts them: the suture slid along its
            # line by more than the search window (a fast slide, an acceleration); look for the one common
            # shift that puts the markers' lattice on the dips of the whole visible thread (or say why not)
            shift = self._shift_search(img, trk, fit.line, pred, half_width)
            if isinstance(shift, str):
                log.debug("tracking: %s", shift)
                if isinstance(step, str) or n_acc < cfg.min_track_markers:
                    return self._lost(f"tracking: {shift}")
            elif shift != 0.0:
                codes = self._last_codes
                pred2 = pred + shift
                in_view2 = self._in_view(trk, fit.line, pred2, half_width, w, h)
                step2 = (self._measure_step(img, trk, fit.line, pred2, in_view2, half_width, shift)
                         if in_view2.sum() >= 2 else "fewer than 2 markers in the view")
                if not isinstance(step2, str) and int(step2[3].sum()) > n_acc:
                    log.debug("tracking: the markers slid %+.1f px beyond the prediction", shift)
                    pred, step, moved = pred2, step2, shift
                else:
                    self._last_codes = codes  # the gate codes of the step kept
        if not isinstance(step, str) and int(step[3].sum()) >= 2:
            # the prediction missed by more than a few px (an acceleration): the dip fits started from the
            # correlation peaks, some px from the dips, and two iterations do not converge from there (errors
            # and sigmas of tenths of a px); measure again from the prediction moved by the markers' median miss
            iv1, acc1 = step[0], step[3]
            miss = float(np.median(step[2][0][acc1] - pred[iv1[acc1]]))
            if abs(miss) > 2.0:
                codes = self._last_codes
                pred2 = pred + miss
                in_view2 = self._in_view(trk, fit.line, pred2, half_width, w, h)
                step2 = (self._measure_step(img, trk, fit.line, pred2, in_view2, half_width, moved + miss)
                         if in_view2.sum() >= 2 else "fewer than 2 markers in the view")
                if not isinstance(step2, str) and int(step2[3].sum()) >= int(acc1.sum()):
                    pred, step = pred2, step2
                else:
                    self._last_codes = codes
        if isinstance(step, str):
            return self._lost(f"tracking: {step}")
        iv, rejected, (s_m, sigma, rp, depth, mlen), acc = step
        ids_acc = trk.ids[iv[acc]]
        good, req = self._required(ids_acc)
        if not good:
            detail = "; ".join(f"{k}: {v}" for k, v in sorted(rejected.items()))
            return self._lost(f"tracking: {req} ({detail})" if detail else f"tracking: {req}")
        s_acc = s_m[acc]
        if np.any(np.diff(s_acc) <= 0):
            return self._lost("tracking: marker order changed")
        # the new state (compiled): measured markers where they are, the others on the lattice of the measured ones
        sig_acc = sigma[acc]
        s_new, vel, lengths, seen, depth_ref, sigma_ref, lat_resid, lat_c = _kernels.track_state(
            trk.s_markers, pred, trk.lengths, trk.depth_ref, trk.sigma_ref, trk.lat_resid, float(trk.lat_c),
            ids_acc, s_acc, sig_acc, mlen[acc], depth[acc])
        # a marker dropped for not being like itself (depth, length, residual) for 5 frames in a row, while on
        # the lattice: its running values were taken when it was not itself (glare, half hidden): take them anew
        strikes = np.zeros(trk.ids.size, dtype=np.int64) if trk.strikes is None else trk.strikes.copy()
        strikes[ids_acc] = 0
        rel = np.flatnonzero((self._last_codes >= 4) & (self._last_codes <= 6))
        if rel.size:
            ids_rel = trk.ids[iv[rel]]
            strikes[ids_rel] += 1
            for j, k in zip(rel, ids_rel):
                if strikes[k] >= 5:
                    depth_ref[k], lengths[k], sigma_ref[k] = depth[j], mlen[j], sigma[j]
                    strikes[k] = 0
        self._track = _Track(trk.line_chan, trk.chan, fit, s_new, trk.ids, L, half_width, trk.template, vel,
                             lengths, seen, depth_ref, sigma_ref, lat_resid, lat_c, strikes)
        return self._observation(self._track, s_acc, ids_acc, sig_acc, mlen[acc], rejected)

    def _in_view(self, trk: _Track, line: Centreline, pred: NDArray[np.float64], half_width: int, w: int,
                 h: int) -> NDArray[np.bool_]:
        """Which markers predicted at ``pred`` have their search and fit window inside the image
        (:func:`mono_core._kernels.markers_in_view`): the others are out of view."""
        (ox, oy), (ux, uy), (q0, q1, q2) = line.origin_px.tolist(), line.direction.tolist(), line.quad.tolist()
        return _kernels.markers_in_view(ox, oy, ux, uy, q0, q1, q2, np.ascontiguousarray(pred, dtype=np.float64),
                                        trk.lengths, float(trk.length_px), float(self.config.search_px),
                                        half_width + 2.0, w, h)

    def _measure_step(self, img: NDArray[np.uint8], trk: _Track, line: Centreline, pred: NDArray[np.float64],
                      in_view: NDArray[np.bool_], half_width: int, shift: float = 0.0) -> tuple | str:
        """Measure and gate the markers in view at their predicted abscissae ``pred`` (all identities), which
        the caller moved by ``shift`` from the constant-velocity prediction (the gate's jump test tolerates a
        part of the markers' common miss of that prediction):
        ``(iv, rejected, (s_m, sigma, ncc_peak, depth, lengths), accepted)`` or a reason."""
        L, W = trk.length_px, self.config.search_px
        rejected = {} if in_view.all() else {int(k): "out of view" for k in trk.ids[~in_view]}
        iv = np.flatnonzero(in_view)
        pred_iv = pred[iv]
        res = self._measure_markers(img, trk.chan, line, pred_iv[0] - L - W - 8, pred_iv[-1] + L + W + 8,
                                    half_width, L, trk.template, pred_iv, W, trk.lengths[iv],
                                    width_px=trk.fit.width_px)  # the followed width (smoothed over ~4 frames)
        if isinstance(res, str):
            return res
        acc, why = self._gate(img, trk, line, iv, pred_iv - shift, half_width, *res)
        for j in np.flatnonzero(~acc):
            rejected[int(trk.ids[iv[j]])] = why[j]
        return iv, rejected, res, acc

    def _shift_search(self, img: NDArray[np.uint8], trk: _Track, line: Centreline, pred: NDArray[np.float64],
                      half_width: int) -> float | str:
        """The common shift along the line (px) that puts the track's markers, predicted at ``pred``, on the
        marker dips of the whole visible thread; 0.0 when the prediction itself is the best; a reason when the
        shift is ambiguous or no dips are found.

        Every dip of the profile along the line inside the image (correlation >= ``ncc_min`` with a template of
        the shortest, median or longest band) proposes the shifts that put one of the markers on it; each
        shift is scored by the markers it puts on a dip (within ``search_px`` or 15 % of a gap, after refining
        the shift to their median offset), minus the markers it puts in view on no dip (a marker where the
        thread is seen without one, or beyond the thread's end), minus the dips in view left without a marker.
        A shift by one marker gap explains the dips as well as the right one only when no end of the marker
        row is in view (a periodic row); then the smaller shift wins if it is smaller by 0.3 gap, else the
        identities are ambiguous and the frame is lost saying so."""
        cfg = self.config
        h, w = img.shape[:2]
        lo, hi = s_range_in_image(line.origin_px, line.direction, w, h, margin_px=half_width + 3.0)
        if not (np.isfinite(lo) and hi - lo > 4 * trk.length_px):
            return "the line leaves the image"
        s = np.arange(math.ceil(lo), math.floor(hi) + 1.0)
        prof = line_profile(img, trk.chan.index, line, s, half_width=half_width, invert=trk.chan.invert)
        good = np.isfinite(prof)
        if good.sum() < 4 * trk.length_px:
            return "too little of the thread in the view to search for the markers"
        ii = np.flatnonzero(good)
        s, prof = s[ii[0]: ii[-1] + 1], np.where(good, prof, np.nanmedian(prof))[ii[0]: ii[-1] + 1]
        best = np.full(prof.size, -np.inf)
        for length in sorted({float(np.min(trk.lengths)), float(np.median(trk.lengths)),
                              float(np.max(trk.lengths))}):
            tm = dip_template(max(length, 1.0), blur_sigma_px=cfg.template_blur_px)
            r = ncc(prof, tm)
            if r.size:
                idx = np.arange(r.size) + tm.size // 2
                best[idx] = np.maximum(best[idx], r)
        peaks = local_maxima(np.where(np.isfinite(best), best, -1.0), min_value=cfg.ncc_min,
                             min_separation=max(3, int(1.5 * np.min(trk.lengths))))
        if peaks.size < 2:
            return f"{peaks.size} marker dip(s) along the visible thread"
        # only dips on the thread: beyond its end (or where it is hidden) the tissue's texture has dips too
        on = self._on_thread(img, trk, line, s)
        peaks = peaks[on[peaks]]
        if peaks.size < 2:
            return f"{peaks.size} marker dip(s) along the visible thread"
        c = s[peaks]
        c_in = self._in_view(trk, line, c, half_width, w, h)  # dips where a marker would be in view
        gaps = np.abs(np.gradient(pred)) if pred.size > 1 else np.full(1, np.inf)
        tol = np.maximum(cfg.search_px, 0.15 * gaps)
        reach = 1.5 * float(np.max(gaps)) + cfg.search_px

        def score(d: float) -> tuple[int, float, int]:
            for _ in range(2):
                q = pred + d
                dist = np.abs(q[:, None] - c[None, :])
                j = np.argmin(dist, axis=1)
                hit = dist[np.arange(q.size), j] <= tol
                if not hit.any():
                    break
                d = d + float(np.median(c[j[hit]] - q[hit]))
            q = pred + d
            dist = np.abs(q[:, None] - c[None, :])
            j = np.argmin(dist, axis=1)
            inside = self._in_view(trk, line, q, half_width, w, h)
            k_s = np.clip(np.rint(q - s[0]).astype(np.intp), 0, s.size - 1)
            inside &= on[k_s] & (q >= s[0]) & (q <= s[-1])  # a marker beyond the thread's end is not seen
            hit = inside & (dist[np.arange(q.size), j] <= tol)
            used = np.zeros(c.size, dtype=bool)
            used[j[hit]] = True
            n_hit = int(np.unique(j[hit]).size)
            return n_hit - int((inside & ~hit).sum()) - int((c_in & ~used).sum()), d, n_hit

        hyps: list[tuple[int, float, int]] = []
        for d0 in [0.0] + sorted({float(v) for v in (c[None, :] - pred[:, None]).ravel() if abs(v) <= reach}):
            sc, d, n_hit = score(d0)
            if n_hit < 2:
                continue
            same = [k for k, hh in enumerate(hyps) if abs(hh[1] - d) < 0.5 * float(np.min(gaps))]
            if same:
                if (sc, -abs(d)) > (hyps[same[0]][0], -abs(hyps[same[0]][1])):
                    hyps[same[0]] = (sc, d, n_hit)
                continue
            hyps.append((sc, d, n_hit))
        if not hyps:
            return "no shift of the markers along the line puts two of them on dips"
        hyps.sort(key=lambda hh: (-hh[0], abs(hh[1])))
        log.debug("shift search: dips at %s; (score, shift, markers on dips) %s", np.round(c, 1), hyps[:4])
        sc, d, _ = hyps[0]
        if len(hyps) > 1 and hyps[1][0] == sc and abs(hyps[1][1]) - abs(d) < 0.3 * float(np.median(gaps)):
            return (f"marker identities ambiguous: the markers slid {d:+.0f} or {hyps[1][1]:+.0f} px beyond the "
                    f"prediction along the line, and both explain the dips seen")
        return 0.0 if abs(d) <= cfg.search_px else d

    def _on_thread(self, img: NDArray[np.uint8], trk: _Track, line: Centreline, s: NDArray[np.float64],
                   ) -> NDArray[np.bool_]:
        """Which samples ``s`` along ``line`` are on the thread: its ridge (centre minus both sides, in the line
        channel) at least 40 % of the track's ridge height, over a running median of 5 samples, with the gaps
        of a marker band closed (a dark band may undo the ridge there), in runs of at least 3 band lengths."""
        width = trk.fit.width_px if np.isfinite(trk.fit.width_px) else 4.0
        side = 0.5 * width + 3.0
        t = np.array([-side - 1.0, -side, -1.0, 0.0, 1.0, side, side + 1.0])
        st = sample_strip(img, trk.line_chan.index, line, s, t, invert=trk.line_chan.invert)
        ridge = st[2:5].mean(axis=0) - 0.5 * (st[:2].mean(axis=0) + st[5:].mean(axis=0))
        ridge = np.where(np.isfinite(ridge), ridge, -np.inf)
        if ridge.size >= 5:
            pad = np.pad(ridge, 2, mode="edge")
            ridge = np.median(np.lib.stride_tricks.sliding_window_view(pad, 5), axis=1)
        height = trk.fit.height if np.isfinite(trk.fit.height) and trk.fit.height > 0 else float(np.nanmax(ridge))
        on = ridge >= 0.4 * height
        close = int(math.ceil(2.0 * float(np.max(trk.lengths)) + 4.0))
        idx = np.flatnonzero(on)
        if idx.size:
            for a, b in zip(idx[:-1], idx[1:]):
                if 1 < b - a <= close:
                    on[a:b] = True
        # drop short runs (a light streak of tissue)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a < 3.0 * trk.length_px:
                on[a:b] = False
        return on

    def _gate(self, img: NDArray[np.uint8], trk: _Track, line: Centreline, iv: NDArray[np.intp],
              pred: NDArray[np.float64], half_width: int, s_m: NDArray[np.float64], sigma: NDArray[np.float64],
              rp: NDArray[np.float64], depth: NDArray[np.float64], mlen: NDArray[np.float64],
              ) -> tuple[NDArray[np.bool_], list[str]]:
        """The per-marker gate of a tracking step: ``(accepted (m,), reason per marker)``.

        A measured marker is dropped (for this frame, named) when its dip is not a marker's: no fit, a
        correlation below ``ncc_min``, a shallow dip; or when it is not like ITSELF in the previous frames
        (depth, band length, fit residual sigma, each relative to its running value and divided by the frame's
        median ratio, so that an exposure step or a blurred frame passes whole); clipped pixels at it (glare:
        more than twice the frame's median count, so an over-exposed white thread passes whole); a jump
        against the other markers' motion (more than ``max_spacing_change`` of a gap plus a quarter of their
        common miss of the prediction, ``_kernels.MISS_SPREAD``); or, for a marker coming back, a position off
        the lattice of the others. Compiled (:func:`mono_core._kernels.gate_markers`,
        :func:`mono_core._kernels.saturated_counts`; numpy references in :mod:`mono_core._reference`)."""
        cfg = self.config
        img3, ch, ox, oy, ux, uy, q0, q1, q2 = kernel_line_args(img, trk.chan.index, line)
        sat = _kernels.saturated_counts(img3, ch, ox, oy, ux, uy, q0, q1, q2, s_m, mlen, int(half_width),
                                        float(_SATURATED))
        args = (s_m, sigma, rp, depth, mlen, sat, pred, trk.ids[iv], trk.seen, trk.depth_ref, trk.lengths,
                trk.sigma_ref, trk.lat_resid, trk.s_markers, float(cfg.ncc_min), 0.35 * trk.chan.contrast_grey,
                float(cfg.gate_depth_ratio), float(cfg.gate_length_change), float(cfg.gate_sigma_ratio),
                float(cfg.max_spacing_change), float(trk.lat_c))
        code, val, val2 = self._gate_codes(args)
        self._last_codes = code
        acc = code == 0
        why = [""] * s_m.size
        for j in np.flatnonzero(~acc):
            why[j] = _gate_reason(int(code[j]), float(val[j]), float(val2[j]), cfg,
                                  0.35 * trk.chan.contrast_grey)
        return acc, why

    @staticmethod
    def _gate_codes(args: tuple) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
        """:func:`mono_core._kernels.gate_markers` (a method so that a test can compare it with the reference)."""
        return _kernels.gate_markers(*args)
