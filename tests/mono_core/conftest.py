"""Shared fixtures: small synthetic scenes (640x512) from ``service.synthetic`` so the suite stays fast."""

from __future__ import annotations

import numpy as np
import pytest

from service.synthetic import SyntheticRig, preset, render_frame

SMALL = dict(n_markers=4, spacing_mm=8.0, diameter_mm=0.45)


def small_rig() -> SyntheticRig:
    return SyntheticRig.endoscope(width_px=640, height_px=512, f_px=700.0)


def small_preset(name: str = "paper", **kw):
    opts = dict(SMALL)
    opts.update(kw)
    return preset(name, rig=small_rig(), **opts)


@pytest.fixture(scope="session")
def paper_frames():
    """12 frames of a still, paper-like suture (640x512, noise 2 grey levels) and its scenario."""
    sc = small_preset("paper", n_frames=12, seed=3)
    return sc, [render_frame(sc, i) for i in range(12)]


def truth_line(markers_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit direction, point) of the least-squares line through true marker centres."""
    c = markers_px.mean(axis=0)
    _, _, vt = np.linalg.svd(markers_px - c)
    u = vt[0]
    return (u if u[0] > 0 else -u), c


@pytest.fixture(scope="session")
def make_scene():
    """Factory: ``make_scene(name, **overrides)`` -> a small (640x512) scenario."""
    return small_preset


@pytest.fixture(scope="session")
def line_through():
    """Factory: ``line_through(markers_px)`` -> (unit direction, point) of the line through them."""
    return truth_line
