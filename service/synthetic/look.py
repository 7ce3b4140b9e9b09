"""The appearance of a synthetic scene (thread, markers, tissue, camera response), separate from its geometry.

``Look.default()`` is the renderer's historical look (a smooth blue-violet thread with black bands on pink tissue
with a few vessels and highlights); the renderer takes its original code path for it, so images rendered with it
are pixel-identical to those rendered before looks existed. ``Look.random(seed)`` draws another look: thread
colours and materials (white braided, blue/violet monofilament, green; matte or with an off-centre specular
stripe), marker bands of varying ink density, soft or ragged ends and length, tissue backgrounds of several
texture scales with branching vessels crossing under the thread, blood and specular spots of varying size, and
vignetting, exposure and gamma. A look does not move a marker's centre (the ground truth): length jitter is
symmetric about the centre and ragged ends are odd across the thread (and integrated over each pixel's width),
so the centroid of a band's image stays on the projection of its centre (to ~0.015 px, at half size too). A braid
or a broken specular stripe do move the apparent centre: that is their point. The braid and the stripe's wet
patches are attached to the material (they move and stretch with the thread).

Lengths given in px are at the reference rig's focal length (1100 px) and scale with the rig's focal length, so a
reduced-size rig (``evaluate.run_condition(scale=0.5)``) renders the same scene smaller.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from mono_core.errors import InputError

__all__ = ["Look", "REFERENCE_FOCAL_PX", "apply_gamma", "render_tissue"]

#: focal length (px) at which a look's pixel sizes are given
REFERENCE_FOCAL_PX = 1100.0

#: thread materials of :meth:`Look.random`: (name, thread BGR, marker BGR, braid amplitude range, stripe range)
_MATERIALS = (
    ("white braided", (222.0, 226.0, 230.0), (38.0, 34.0, 30.0), (0.12, 0.30), (0.0, 60.0)),
    ("blue monofilament", (175.0, 95.0, 45.0), (40.0, 30.0, 25.0), (0.0, 0.0), (0.0, 110.0)),
    ("violet monofilament", (150.0, 60.0, 115.0), (35.0, 25.0, 30.0), (0.0, 0.0), (0.0, 110.0)),
    ("green braided", (90.0, 150.0, 60.0), (25.0, 35.0, 20.0), (0.08, 0.22), (0.0, 70.0)),
    ("green monofilament", (110.0, 170.0, 70.0), (30.0, 40.0, 25.0), (0.0, 0.0), (0.0, 110.0)),
)

#: tissue palettes of :meth:`Look.random`: (name, base BGR, vessel BGR)
_TISSUES = (
    ("pink mucosa", (118.0, 132.0, 200.0), (70.0, 60.0, 150.0)),
    ("dark red tissue", (45.0, 45.0, 120.0), (30.0, 25.0, 80.0)),
    ("pale fascia", (150.0, 165.0, 205.0), (80.0, 70.0, 165.0)),
    ("liver", (40.0, 50.0, 95.0), (25.0, 25.0, 60.0)),
    ("yellow fat", (95.0, 170.0, 215.0), (60.0, 70.0, 160.0)),
)


@dataclass(frozen=True)
class Look:
    """How a scene looks. Colours are BGR 0-255; ``None`` keeps the scenario's own value.

    Attributes
    ----------
    name : str
        Short label (``"default"``, or the material and tissue of a random look).
    seed : int
        Seed of the look's own random details (vessel layout, ragged ends, band lengths).
    thread_bgr, marker_bgr : tuple of 3 floats or None
        Thread and marker ink colours (``None``: the ``SutureSpec``'s).
    braid : float
        Relative amplitude of a braided texture on the thread (0: smooth monofilament).
    braid_pitch_mm : float
        Period of the braid along the thread, mm.
    shading : float
        Cylindrical shading across the thread (0: flat; 0.3: edges 30 % darker).
    stripe : float
        Peak of a specular stripe along the thread, grey levels added (0: matte).
    stripe_offset : float
        Centre of the stripe across the thread, fraction of the radius (0: centred; +-0.5: off-centre).
    stripe_width : float
        Its 1-sigma width, fraction of the radius.
    stripe_mottle : float
        How broken the stripe is along the thread (0: continuous, 1: in patches).
    ink : float
        Marker ink density, 0-1 (1: the marker colour; 0.6: a pale band).
    edge_mm : float
        Extra softness of the band ends (1-sigma along the thread, mm).
    ragged_mm : float
        Amplitude of ragged band ends (varying across the thread, zero-mean), mm.
    length_jitter_mm : float
        1-sigma jitter of each band's length (symmetric about its centre), mm.
    tissue_bgr, vessel_bgr : tuple of 3 floats or None
        Tissue base and vessel colours (``None``: the default look's).
    texture_low, texture_mid : float
        Amplitudes (grey levels) of the low- and mid-frequency tissue texture.
    texture_sigma_px : float
        Scale of the mid-frequency texture, px.
    vessels : int or None
        Vessels (``None``: the scenario's ``vessels``).
    crossing_vessels : int
        Extra vessels drawn through the middle of the image, so that they cross under the thread.
    branches : int
        Branches per vessel.
    vessel_width_px : (float, float)
        Range of vessel widths, px.
    blood : int
        Pools of blood.
    spots : int or None
        Specular spots on the tissue (``None``: the scenario's ``highlights``).
    spot_size_px : (float, float)
        Range of their 1-sigma sizes, px.
    vignetting : float
        Darkening at the image corners (fraction; 0: none).
    exposure : float
        Gain applied to the whole image.
    gamma : float
        Response ``255 (I / 255) ** (1 / gamma)`` after the gain and the noise.
    noise_grey : float or None
        Sensor noise, 1-sigma grey levels (``None``: the scenario's).
    blur_sigma_px : float or None
        Optics blur, px at the reference focal length (``None``: the scenario's).
    """

    name: str = "default"
    seed: int = 0
    thread_bgr: tuple[float, float, float] | None = None
    marker_bgr: tuple[float, float, float] | None = None
    braid: float = 0.0
    braid_pitch_mm: float = 0.45
    shading: float = 0.0
    stripe: float = 0.0
    stripe_offset: float = 0.0
    stripe_width: float = 0.25
    stripe_mottle: float = 0.0
    ink: float = 1.0
    edge_mm: float = 0.0
    ragged_mm: float = 0.0
    length_jitter_mm: float = 0.0
    tissue_bgr: tuple[float, float, float] | None = None
    vessel_bgr: tuple[float, float, float] | None = None
    texture_low: float = 10.0
    texture_mid: float = 40.0
    texture_sigma_px: float = 3.0
    vessels: int | None = None
    crossing_vessels: int = 0
    branches: int = 0
    vessel_width_px: tuple[float, float] = (2.0, 5.0)
    blood: int = 0
    spots: int | None = None
    spot_size_px: tuple[float, float] = (1.5, 5.0)
    vignetting: float = 0.0
    exposure: float = 1.0
    gamma: float = 1.0
    noise_grey: float | None = None
    blur_sigma_px: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 <= self.ink <= 1.0:
            raise InputError(f"Look.ink must be within 0..1, got {self.ink}")
        for name in ("braid", "shading", "stripe", "stripe_mottle", "edge_mm", "ragged_mm", "length_jitter_mm",
                     "vignetting", "texture_low", "texture_mid", "crossing_vessels", "branches", "blood"):
            if getattr(self, name) < 0:
                raise InputError(f"Look.{name} must be >= 0, got {getattr(self, name)}")
        if not (self.exposure > 0 and self.gamma > 0 and self.braid_pitch_mm > 0 and self.texture_sigma_px > 0
                and self.stripe_width > 0):
            raise InputError("Look.exposure, gamma, braid_pitch_mm, texture_sigma_px, stripe_width must be > 0")

    # ------------------------------------------------------------------------------------------------ factories
    @classmethod
    def default(cls) -> Look:
        """The renderer's historical look (pixel-identical images)."""
        return cls()

    @property
    def is_default(self) -> bool:
        """True for :meth:`default` (the renderer then takes its original code path)."""
        return self == Look()

    @classmethod
    def random(cls, seed: int) -> Look:
        """A look drawn from the families above, reproducibly from ``seed``."""
        rng = np.random.default_rng([int(seed), 0x100C])
        mname, thread, marker, braid_r, stripe_r = _MATERIALS[int(rng.integers(len(_MATERIALS)))]
        tname, tissue, vessel = _TISSUES[int(rng.integers(len(_TISSUES)))]
        jitter = lambda c, s: tuple(float(np.clip(v * rng.uniform(1 - s, 1 + s), 0, 255)) for v in c)  # noqa: E731
        matte = rng.random() < 0.3
        stripe = 0.0 if matte else float(rng.uniform(max(stripe_r[0], 30.0), max(stripe_r[1], 40.0)))
        offset = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.25, 0.6))
        braid = float(rng.uniform(*braid_r)) if braid_r[1] > 0 else 0.0
        ink = float(rng.uniform(0.55, 1.0))
        soft = rng.random() < 0.5
        desc = [mname, "matte" if matte else f"stripe {offset:+.2f}r", f"ink {ink:.2f}", tname]
        return cls(
            name=", ".join(desc), seed=int(seed),
            thread_bgr=jitter(thread, 0.08), marker_bgr=jitter(marker, 0.2), braid=braid,
            braid_pitch_mm=float(rng.uniform(0.35, 0.6)), shading=float(rng.uniform(0.1, 0.4)),
            stripe=stripe, stripe_offset=offset, stripe_width=float(rng.uniform(0.12, 0.3)),
            stripe_mottle=float(rng.uniform(0.0, 0.8)), ink=ink,
            edge_mm=float(rng.uniform(0.05, 0.25)) if soft else 0.0,
            ragged_mm=0.0 if soft else float(rng.uniform(0.03, 0.12)),
            length_jitter_mm=float(rng.uniform(0.0, 0.15)),
            tissue_bgr=jitter(tissue, 0.1), vessel_bgr=jitter(vessel, 0.15),
            texture_low=float(rng.uniform(6.0, 25.0)), texture_mid=float(rng.uniform(15.0, 50.0)),
            texture_sigma_px=float(rng.choice([1.5, 3.0, 6.0, 12.0])),
            vessels=int(rng.integers(3, 12)), crossing_vessels=int(rng.integers(1, 4)),
            branches=int(rng.integers(0, 4)), vessel_width_px=(float(rng.uniform(1.5, 3.0)),
                                                              float(rng.uniform(4.0, 10.0))),
            blood=int(rng.integers(0, 4)), spots=int(rng.integers(5, 40)),
            spot_size_px=(float(rng.uniform(0.8, 2.0)), float(rng.uniform(3.0, 12.0))),
            vignetting=float(rng.uniform(0.0, 0.45)), exposure=float(rng.uniform(0.75, 1.2)),
            gamma=float(rng.uniform(0.8, 1.25)), noise_grey=float(rng.uniform(1.5, 4.0)),
            blur_sigma_px=float(rng.uniform(0.7, 1.4)),
        )

    def describe(self) -> str:
        """One line for reports."""
        if self.is_default:
            return "default look"
        return (f"look {self.seed}: {self.name}, edges " +
                (f"soft {self.edge_mm:.2f} mm" if self.edge_mm else f"ragged {self.ragged_mm:.2f} mm") +
                f", vessels {self.vessels}+{self.crossing_vessels} crossing, blood {self.blood}, spots {self.spots}, "
                f"vignetting {self.vignetting:.2f}, exposure {self.exposure:.2f}, gamma {self.gamma:.2f}, "
                f"noise {'scene' if self.noise_grey is None else format(self.noise_grey, '.1f')}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready parameters."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v) for f in fields(self)}

    def replace(self, **changes: Any) -> Look:
        """A copy with some fields changed."""
        return Look(**{**asdict(self), **changes})

    # ------------------------------------------------------------------------------------------------ photometry
    def photometric(self, img: NDArray[np.float32], px_scale: float) -> None:
        """Vignetting and exposure gain, in place (before the sensor noise)."""
        if self.vignetting:
            img *= _vignette(img.shape[0], img.shape[1], float(self.vignetting))[..., None]
        if self.exposure != 1.0:
            img *= np.float32(self.exposure)

    def response(self, img: NDArray[np.float32]) -> None:
        """The gamma response, in place (after the noise; clips to 0..255)."""
        np.clip(img, 0, 255, out=img)
        if self.gamma != 1.0:
            apply_gamma(img, self.gamma)


def apply_gamma(img: NDArray[np.float32], gamma: float) -> None:
    """``img = 255 (img / 255) ** (1 / gamma)`` in place, for ``img`` (H, W, 3) float32 within 0..255."""
    img *= np.float32(1.0 / 255.0)
    flat = img.reshape(img.shape[0], -1)  # cv2.pow is SIMD (np.power on float32 is ~10x slower)
    cv2.pow(flat, 1.0 / gamma, dst=flat)
    img *= np.float32(255.0)


@lru_cache(maxsize=8)
def _vignette(height: int, width: int, strength: float) -> NDArray[np.float32]:
    y = (np.arange(height, dtype=np.float32) - (height - 1) / 2) / ((height - 1) / 2)
    x = (np.arange(width, dtype=np.float32) - (width - 1) / 2) / ((width - 1) / 2)
    r2 = (y[:, None] ** 2 + x[None, :] ** 2) / 2.0
    out = (1.0 - np.float32(strength) * r2).astype(np.float32)
    out.setflags(write=False)
    return out


def _curve(rng: np.random.Generator, p0: NDArray[np.float64], ang: float, length: float,
           bend: float) -> NDArray[np.float64]:
    t = np.linspace(-0.5, 0.5, 60)[:, None]
    d = np.array([math.cos(ang), math.sin(ang)])
    n = np.array([-d[1], d[0]])
    return p0 + t * length * d + (1 - 4 * t * t) * bend * n


def render_tissue(look: Look, *, seed: int, height: int, width: int, px_scale: float, vessels: int,
                  spots: int) -> NDArray[np.float32]:
    """A tissue background (H, W, 3) float32 BGR for a non-default look.

    Parameters
    ----------
    seed : int
        The scenario's seed (mixed with the look's).
    px_scale : float
        The rig's focal length over :data:`REFERENCE_FOCAL_PX`: pixel sizes scale with it.
    vessels, spots : int
        Counts when the look leaves them to the scenario (``None`` in the look).
    """
    rng = np.random.default_rng([int(seed), int(look.seed), 7919])
    base = np.asarray(look.tissue_bgr or (118.0, 132.0, 200.0), np.float32)
    vessel_bgr = np.asarray(look.vessel_bgr or (70.0, 60.0, 150.0), np.float32)
    tint = base / max(float(base.max()), 1.0)
    cell = max(int(64 * px_scale), 8)
    low = cv2.resize(rng.standard_normal((max(height // cell, 2), max(width // cell, 2), 3)).astype(np.float32),
                     (width, height), interpolation=cv2.INTER_CUBIC)
    sig = max(look.texture_sigma_px * px_scale, 0.6)
    mid = cv2.GaussianBlur(rng.standard_normal((height, width)).astype(np.float32), (0, 0), sig)
    mid *= np.float32(1.0 / max(float(mid.std()), 1e-6) * 0.35)  # comparable amplitude at every scale
    fine = cv2.GaussianBlur(rng.standard_normal((height, width)).astype(np.float32), (0, 0), max(0.8 * px_scale, 0.5))
    fine *= np.float32(1.0 / max(float(fine.std()), 1e-6) * 0.1)
    low = low.mean(axis=2, keepdims=True) * tint * 1.5 + 0.3 * (low - low.mean(axis=2, keepdims=True))
    img = base + np.float32(look.texture_low) * low + (np.float32(look.texture_mid) * (mid + fine))[..., None] * tint
    # vessels (some forced through the middle of the image, where the thread is), with branches
    canvas = np.zeros((height, width), np.float32)
    n_vessels = vessels if look.vessels is None else look.vessels
    centre = np.array([width / 2.0, height / 2.0])
    for k in range(n_vessels + look.crossing_vessels):
        if k < n_vessels:
            p0 = rng.uniform([0, 0], [width, height])
        else:
            p0 = centre + rng.uniform(-0.25, 0.25, 2) * [width, height]
        length = rng.uniform(0.3, 1.0) * max(width, height)
        ang = rng.uniform(0, math.pi)
        w0, w1 = look.vessel_width_px
        width_px = rng.uniform(w0, w1) * px_scale
        depth = rng.uniform(0.5, 1.0)  # deeper vessels are fainter
        pts = _curve(rng, p0, ang, length, rng.normal(0, 0.15) * length)
        cv2.polylines(canvas, [np.round(pts * 16).astype(np.int32)], False, depth,
                      max(int(round(width_px)), 1), cv2.LINE_AA, shift=4)
        for _ in range(look.branches):
            j = int(rng.integers(5, 55))
            b_ang = ang + rng.choice([-1, 1]) * rng.uniform(0.4, 1.1)
            b_len = rng.uniform(0.15, 0.4) * length
            bp = _curve(rng, pts[j], b_ang, b_len, rng.normal(0, 0.1) * b_len)
            bp = bp - bp[0] + pts[j]
            cv2.polylines(canvas, [np.round(bp * 16).astype(np.int32)], False, depth * 0.8,
                          max(int(round(0.6 * width_px)), 1), cv2.LINE_AA, shift=4)
    v = np.clip(cv2.GaussianBlur(canvas, (0, 0), max(0.8 * px_scale, 0.5)), 0, 1)[..., None]
    img = img * (1 - v) + v * vessel_bgr
    # blood: dark red pools with irregular edges and a wet rim
    for _ in range(look.blood):
        mask = np.zeros((height, width), np.float32)
        c = rng.uniform([0, 0], [width, height])
        r = rng.uniform(20, 90) * px_scale
        for _ in range(6):
            cc = c + rng.normal(0, 0.5 * r, 2)
            cv2.ellipse(mask, (int(cc[0]), int(cc[1])), (int(r * rng.uniform(0.4, 1)), int(r * rng.uniform(0.3, 0.8))),
                        float(rng.uniform(0, 180)), 0, 360, 1.0, -1, cv2.LINE_AA)
        mask = np.clip(cv2.GaussianBlur(mask, (0, 0), max(2.0 * px_scale, 0.7)), 0, 1)[..., None]
        blood = np.array([15.0, 15.0, 95.0], np.float32) * (1.0 + 0.5 * mid[..., None])
        img = img * (1 - 0.85 * mask) + 0.85 * mask * blood
    # specular spots of varying size (saturating at their centre)
    n_spots = spots if look.spots is None else look.spots
    s0, s1 = look.spot_size_px
    for _ in range(n_spots):
        cx, cy = rng.uniform([0, 0], [width, height])
        s = math.exp(rng.uniform(math.log(s0), math.log(s1))) * px_scale
        ax = rng.uniform(1.0, 3.0)
        th = rng.uniform(0, math.pi)
        R = 4 * s * ax
        x0, x1 = int(max(cx - R, 0)), int(min(cx + R + 1, width))
        y0, y1 = int(max(cy - R, 0)), int(min(cy + R + 1, height))
        if x0 >= x1 or y0 >= y1:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        u = (xx - cx) * math.cos(th) + (yy - cy) * math.sin(th)
        w = -(xx - cx) * math.sin(th) + (yy - cy) * math.cos(th)
        g = np.exp(-(u * u / (ax * ax) + w * w) / (2 * s * s))
        img[y0:y1, x0:x1] += (260.0 - img[y0:y1, x0:x1]) * (0.95 * g)[..., None]
    return img.astype(np.float32)
