import numpy as np
import pytest

from mono_core.channel import choose_channel, choose_marker_channel
from mono_core.line import hough_candidates, image_extent, refine_line
from mono_core.profile import Centreline




def _stripe_image(rng, *, thread_bgr, tissue_bgr, angle_deg=10.0, width=6.0, noise=2.0, h=256, w=320):
    """A straight thread (no markers) on flat tissue, analytic edges, noise in grey levels."""
    y, x = np.mgrid[0:h, 0:w].astype(float)
    a = np.radians(angle_deg)
    d = -(x - w / 2) * np.sin(a) + (y - h / 2) * np.cos(a)
    cover = np.clip(width / 2 + 0.5 - np.abs(d), 0.0, 1.0)
    img = np.empty((h, w, 3))
    for k in range(3):
        img[..., k] = tissue_bgr[k] + cover * (thread_bgr[k] - tissue_bgr[k])
    img += noise * rng.standard_normal(img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("thread,tissue,want", [
    ((175, 95, 45), (110, 120, 200), (2, True)),   # blue thread on red tissue: darkest in R -> inverted R
    ((60, 200, 90), (70, 80, 85), (1, False)),     # green thread: light in G
    ((40, 40, 40), (150, 150, 150), None),         # grey: any channel, inverted
])
def test_channel_choice(thread, tissue, want):
    rng = np.random.default_rng(5)
    img = _stripe_image(rng, thread_bgr=thread, tissue_bgr=tissue)
    a = np.radians(10.0)
    u = np.array([np.cos(a), np.sin(a)])
    line = Centreline(np.array([159.5, 127.5]) + 3.0 * np.array([-u[1], u[0]]), u, np.zeros(3))  # 3 px off
    ch = choose_channel(img, line, np.linspace(-100, 100, 40), half_width_px=8.0)
    if want is None:
        assert ch.invert
    else:
        assert (ch.index, ch.invert) == want
    assert ch.contrast > 10


def test_line_acquisition_and_refinement_against_truth(paper_frames, line_through):
    """Hough + refinement: angle within 0.05 deg, offset within 0.1 px of the line through the true markers."""
    sc, frames = paper_frames
    fr = frames[0]
    img = fr.left
    h, w = img.shape[:2]
    cands = hough_candidates(img, downsample=4)
    assert cands
    u_true, c_true = line_through(fr.truth.markers_px_left)
    best = None
    for line in cands[:4]:
        lo, hi = image_extent(line, w, h)
        s = np.linspace(lo + 4, hi - 4, 48)
        ch = choose_channel(img, line, s, half_width_px=10.0)
        if best is None or ch.contrast > best[1].contrast:
            best = (line, ch)
    line, ch = best
    lo, hi = image_extent(line, w, h)
    s = np.arange(lo + 3, hi - 3, 3.0)
    fit = refine_line(img, ch.index, ch.invert, line, s, search_px=16.0)
    fit = refine_line(img, ch.index, ch.invert, fit.line, s, search_px=12.0, width_px=fit.width_px)
    a, b, c = fit.line.line_px()
    u = np.array([b, -a])
    ang = np.degrees(np.arccos(min(1.0, abs(float(u @ u_true)))))
    off = abs(float(np.array([a, b]) @ c_true + c))
    assert ang < 0.05, ang
    assert off < 0.1, off
    # thread width: 0.45 mm at 60 mm with f 700 px -> 5.25 px
    assert fit.width_px == pytest.approx(0.45 * 700 / 60, abs=0.6)
    assert fit.sag_px < 0.5
    mc = choose_marker_channel(img, fit.line, np.arange(fit.s_lo, fit.s_hi), half_width=1)
    assert mc is not None and mc.contrast_grey > 50


def test_no_line_in_flat_or_noise():
    rng = np.random.default_rng(6)
    assert hough_candidates(np.zeros((256, 320, 3), np.uint8)) == []
    assert hough_candidates(np.full((256, 320), 255, np.uint8)) == []
    noise = rng.integers(0, 256, (256, 320, 3), dtype=np.uint8)
    # pure noise may give weak Hough lines, but none with suture contrast
    for line in hough_candidates(noise)[:4]:
        lo, hi = image_extent(line, 320, 256)
        ch = choose_channel(noise, line, np.linspace(lo + 4, hi - 4, 48), half_width_px=10.0)
        assert ch.contrast < 3.0
