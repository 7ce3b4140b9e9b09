"""The ``curved`` preset: a suture that is not a straight line (a bow, an S, a bend around a tissue edge).

The thread's centreline is a plane curve parametrised by ARC LENGTH ``sigma`` (mm, from the anchor material
point): its unit tangent is ``cos(theta(sigma)) e + sin(theta(sigma)) g`` (``e`` the scenario's direction, ``g``
the bend direction, orthogonal to ``e``), so the arc length between two material points is exact by
construction. Material coordinate ``u`` sits at ``sigma = (1 + strain) (u - u_anchor)`` (uniform stretch): the
true arc length between markers i and j is ``(1 + strain) (u_j - u_i)`` and every segment's material strain is
the applied strain, whatever the shape.

Shapes (``shape``):

- ``bow``: ``theta = theta0 cos(pi w)`` over the thread (``w`` in 0..1 from its first to its last end); bow
  (sagitta) ``bow_mm`` at rest, straightening linearly with the load to ``bow_loaded_mm`` at
  ``loaded_strain`` (1.5 mm over the ~58 mm thread -> 0.15 mm at 1 %); held beyond it.
- ``s``: ``theta = theta0 cos(2 pi w)``: an S of amplitude ``bow_mm`` (each lobe), straightening likewise.
- ``edge``: the thread bent around a tissue edge: curvature ``1 / radius_mm`` at the edge (a raised cosine of
  arc length, total bend ``bend_deg``), straight on either side. The edge is fixed in space relative to the
  anchor (at arc length ``edge_sigma_mm``), so as the thread is loaded its material slides around it; the shape
  itself does not change.

Motion as ``oblique`` (15 -> 55 deg out of the image plane, depth 55-70 mm, +-5 mm translation); the bend plane
is tilted ``bend_tilt_deg`` out of the plane that holds ``e`` and the image's in-plane normal of ``e``, so the
curve has a depth component too. Frames and units: ``docs/conventions.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

from .camera import SyntheticRig
from .scene import Scenario, SutureSpec, _oblique

SHAPES = ("bow", "s", "edge")

__all__ = ["CurvedScenario", "CurveTruth", "SHAPES", "curved_preset", "curve_truth"]


@dataclass(frozen=True)
class CurvedScenario(Scenario):
    """A :class:`~service.synthetic.scene.Scenario` whose thread is a plane curve (module docstring).

    Attributes
    ----------
    shape : str
        ``bow``, ``s`` or ``edge``.
    amplitude_mm : (n_frames,) float
        ``bow``/``s``: the bow (sagitta) or the S's lobe amplitude of each frame, mm (unused for ``edge``).
    bend_direction : (n_frames, 3) float
        Unit bend direction ``g`` of each frame, orthogonal to ``direction``.
    radius_mm, bend_deg, edge_sigma_mm : float
        ``edge``: smallest bend radius, total bend angle, arc position of the edge from the anchor.
    """

    shape: str = "bow"
    amplitude_mm: NDArray[np.float64] = field(default_factory=lambda: np.zeros(1), repr=False)
    bend_direction: NDArray[np.float64] = field(default_factory=lambda: np.zeros((1, 3)), repr=False)
    radius_mm: float = 15.0
    bend_deg: float = 45.0
    edge_sigma_mm: float = 6.0

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.n_frames
        if self.shape not in SHAPES:
            raise InputError(f"CurvedScenario.shape must be one of {SHAPES}, got {self.shape!r}")
        if self.amplitude_mm.shape != (n,) or self.bend_direction.shape != (n, 3):
            raise InputError("CurvedScenario.amplitude_mm must be (n_frames,) and bend_direction (n_frames, 3)")
        if not (self.radius_mm > 0 and 0 < self.bend_deg < 180):
            raise InputError("CurvedScenario.radius_mm must be > 0 and bend_deg in (0, 180)")

    # --------------------------------------------------------------------------------------------- the curve
    def _theta(self, frame: int, sigma: NDArray[np.float64]) -> NDArray[np.float64]:
        """Tangent angle (rad) at arc lengths ``sigma`` (mm from the anchor)."""
        stretch = 1.0 + float(self.strain[frame])
        u0, u1 = self.spec.u_range_mm
        lam = stretch * (u1 - u0)
        if self.shape == "edge":
            total = math.radians(self.bend_deg)
            half = total * self.radius_mm  # raised cosine over +-half: peak curvature 1/R, integral = total
            x = np.clip((sigma - self.edge_sigma_mm) / half, -1.0, 1.0)
            # integral of (1 + cos(pi x)) / 2 from -1 to x, normalised to 0..1
            frac = 0.5 * (x + 1.0) + np.sin(math.pi * x) / (2.0 * math.pi)
            return total * (frac - 0.5)
        w = (sigma - stretch * (u0 - self.u_anchor_mm)) / lam
        amp = float(self.amplitude_mm[frame])
        if self.shape == "bow":
            return (math.pi * amp / lam) * np.cos(math.pi * w)
        return (2.0 * math.pi * amp / lam) * np.cos(2.0 * math.pi * w)

    def curvature_per_mm(self, frame: int, sigma: NDArray[np.float64]) -> NDArray[np.float64]:
        """Curvature (1/mm) at arc lengths ``sigma`` (numerical derivative of the tangent angle)."""
        h = 1e-3
        return np.abs(self._theta(frame, sigma + h) - self._theta(frame, sigma - h)) / (2 * h)

    def _sigma(self, frame: int, u: NDArray[np.float64]) -> NDArray[np.float64]:
        du = u - self.u_anchor_mm
        stretch = 1.0 + float(self.strain[frame])
        if self.clamped:
            return np.where(du > 0, stretch, 1.0) * du
        return stretch * du

    def material_points_mm(self, frame: int, u_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """3D positions (left camera frame, mm) of material points ``u_mm (M,)`` at ``frame``: ``(M, 3)``.

        Integrates the unit tangent from the anchor (Gauss-Legendre, 8 nodes per 0.25 mm: exact to ~1e-12 mm
        for these smooth shapes)."""
        u = np.asarray(u_mm, dtype=np.float64)
        sig = self._sigma(frame, u)
        u0, u1 = self.spec.u_range_mm
        reach = 1.02 * max(abs(float(sig.min(initial=0.0))), abs(float(sig.max(initial=0.0))),
                           (1.0 + abs(float(self.strain[frame]))) * (u1 - u0))
        step = 0.25
        n = int(math.ceil(reach / step))
        edges = np.arange(-n, n + 1) * step
        xg, wg = np.polynomial.legendre.leggauss(8)
        mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * step
        nodes = mid[:, None] + half * xg[None, :]
        th = self._theta(frame, nodes)
        ca = (np.cos(th) * wg).sum(axis=1) * half
        sa = (np.sin(th) * wg).sum(axis=1) * half
        cum_c = np.concatenate([[0.0], np.cumsum(ca)])
        cum_s = np.concatenate([[0.0], np.cumsum(sa)])
        i0 = n  # edges[i0] == 0
        cum_c -= cum_c[i0]
        cum_s -= cum_s[i0]
        # the remainder from the nearest lower grid point to sigma: a short Gauss-Legendre integral
        k = np.clip(np.floor(sig / step).astype(np.intp) + n, 0, 2 * n - 1)
        a = edges[k]
        rem_half = 0.5 * (sig - a)
        rn = 0.5 * (sig + a)[:, None] + rem_half[:, None] * xg[None, :]
        rth = self._theta(frame, rn)
        c = cum_c[k] + (np.cos(rth) * wg).sum(axis=1) * rem_half
        s = cum_s[k] + (np.sin(rth) * wg).sum(axis=1) * rem_half
        e, g = self.direction[frame], self.bend_direction[frame]
        return self.anchor_mm[frame] + np.outer(c, e) + np.outer(s, g)


@dataclass(frozen=True)
class CurveTruth:
    """Ground truth of a curved frame (mm; strains as fractions).

    Attributes
    ----------
    segment_arc_mm : (N - 1,) float
        Arc length of the thread between consecutive markers, mm.
    arc_mm : float
        Arc length between the outermost markers, mm.
    chord_mm : float
        3D distance between the outermost markers, mm.
    strain : float
        Material strain between the outermost markers (arc length / rest arc length - 1).
    segment_strains : (N - 1,) float
    curvature_max_per_mm : float
        Largest curvature of the thread between the outermost markers, 1/mm.
    """

    segment_arc_mm: NDArray[np.float64]
    arc_mm: float
    chord_mm: float
    strain: float
    segment_strains: NDArray[np.float64]
    curvature_max_per_mm: float


def curve_truth(sc: Scenario, frame: int) -> CurveTruth:
    """The arc-length truth of ``frame`` of any scenario (a straight one: arc = chord, curvature 0)."""
    um = sc.spec.u_markers_mm
    rest = np.diff(um)
    if isinstance(sc, CurvedScenario):
        sig = sc._sigma(frame, um)
        seg = np.diff(sig)
        grid = np.linspace(sig[0], sig[-1], 2001)
        kmax = float(sc.curvature_per_mm(frame, grid).max())
    else:  # straight (a sag is not modelled as a curve here)
        m = sc.markers_mm(frame)
        seg = np.linalg.norm(np.diff(m, axis=0), axis=1)
        kmax = 0.0
    m = sc.markers_mm(frame)
    arc = float(seg.sum())
    return CurveTruth(seg, arc, float(np.linalg.norm(m[-1] - m[0])), arc / float(rest.sum()) - 1.0,
                      seg / rest - 1.0, kmax)


def curved_preset(*, rig: SyntheticRig | None, spec: SutureSpec, fps: float, n_frames: int | None,
                  shape: str = "bow", bow_mm: float | None = None, bow_loaded_mm: float | None = None,
                  loaded_strain: float = 0.01, radius_mm: float = 15.0, bend_deg: float = 45.0,
                  edge_sigma_mm: float = 6.0, bend_tilt_deg: float = 30.0,
                  levels: tuple[float, ...] = (0.005, 0.01), hold_s: float = 1.0, rate_per_s: float = 0.01,
                  **kw: Any) -> CurvedScenario:
    """The ``curved`` preset (module docstring): ``oblique``'s motion, trapezoids to 0.5 and 1 % (241 frames at
    30 fps), a ``bow`` (default 1.5 -> 0.15 mm), an ``s`` (1.0 -> 0.1 mm) or an ``edge`` (radius 15 mm, 45 deg)."""
    if shape not in SHAPES:
        raise InputError(f"curved preset: shape must be one of {SHAPES}, got {shape!r}")
    if not loaded_strain > 0:
        raise InputError(f"curved preset: loaded_strain must be > 0, got {loaded_strain!r}")
    default_amp = {"bow": 1.5, "s": 1.0, "edge": 0.0}[shape]
    a0 = default_amp if bow_mm is None else float(bow_mm)
    a1 = 0.1 * a0 if bow_loaded_mm is None else float(bow_loaded_mm)
    base = _oblique(rig=rig, spec=spec, fps=fps, n_frames=n_frames, levels=levels, hold_s=hold_s,
                    rate_per_s=rate_per_s, **kw)
    strain = base.strain
    amp = a0 + (a1 - a0) * np.clip(strain / loaded_strain, 0.0, 1.0)
    e = base.direction
    g_img = np.stack([-e[:, 1], e[:, 0], np.zeros(len(e))], axis=-1)  # in-image normal of e
    g_img /= np.linalg.norm(g_img, axis=1, keepdims=True)
    g_img -= e * (g_img * e).sum(axis=1, keepdims=True)
    g_img /= np.linalg.norm(g_img, axis=1, keepdims=True)
    b = np.cross(e, g_img)
    tilt = math.radians(bend_tilt_deg)
    g = math.cos(tilt) * g_img + math.sin(tilt) * b
    fields = {f: getattr(base, f) for f in Scenario.__dataclass_fields__}
    fields["name"] = "curved"
    return CurvedScenario(**fields, shape=shape, amplitude_mm=amp, bend_direction=g, radius_mm=float(radius_mm),
                          bend_deg=float(bend_deg), edge_sigma_mm=float(edge_sigma_mm))
