"""Shared fixtures for the stereo tests: the renderer's rig, written to disk and loaded, and observations."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

from service.synthetic import SyntheticRig
from stereo.rig import Rig


@dataclass(frozen=True, eq=False)
class Obs:
    """Stand-in with the fields of ``mono_core.tracker.MonoObservation`` (docs/architecture.md)."""

    status: str
    reason: str
    markers_px: NDArray[np.float64]
    marker_ids: NDArray[np.int64]
    sigma_px: NDArray[np.float64]
    line_px: NDArray[np.float64]
    direction_px: NDArray[np.float64]
    straightness_px: float = 0.0
    epoch: int = 0
    rejected_ids: NDArray[np.int64] = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    rejected_reasons: tuple[str, ...] = ()


def make_obs(q_px: NDArray[np.float64], sigma_px: float, *, ids: NDArray[np.int64] | None = None,
             status: str = "ok", reason: str = "") -> Obs:
    """An observation of markers ``q_px`` (already noisy), ordered as given."""
    q = np.asarray(q_px, dtype=np.float64)
    n = len(q)
    if n >= 2:
        d = q[-1] - q[0]
        d = d / np.linalg.norm(d)
        line = np.array([-d[1], d[0], 0.0])
        line[2] = -line[:2] @ q.mean(0)
    else:
        d = np.full(2, np.nan)
        line = np.full(3, np.nan)
    return Obs(status, reason, q, np.arange(n, dtype=np.int64) if ids is None else np.asarray(ids, np.int64),
               np.full(n, float(sigma_px)), line, d)


def lost_obs() -> Obs:
    return Obs("lost", "no suture line found", np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0),
               np.full(3, np.nan), np.full(2, np.nan))


def suture_points(*, angle_deg: float, depth_mm: float, n: int = 5, spacing_mm: float = 10.0,
                  strain: float = 0.0, azimuth_deg: float = 20.0,
                  centre_xy_mm: tuple[float, float] = (0.0, 0.0)) -> NDArray[np.float64]:
    """Markers along a straight suture: ``angle_deg`` out of the left image plane, in-plane direction
    ``azimuth_deg`` from the image x axis, centred at depth ``depth_mm`` (left camera frame, mm)."""
    a, b = math.radians(angle_deg), math.radians(azimuth_deg)
    d = np.array([math.cos(a) * math.cos(b), math.cos(a) * math.sin(b), math.sin(a)])
    u = (np.arange(n) - (n - 1) / 2.0) * spacing_mm * (1.0 + strain)
    c = np.array([centre_xy_mm[0], centre_xy_mm[1], depth_mm])
    return c + u[:, None] * d


@pytest.fixture(scope="session")
def synth_rig() -> SyntheticRig:
    return SyntheticRig.endoscope()


@pytest.fixture(scope="session")
def rig(synth_rig: SyntheticRig, tmp_path_factory: pytest.TempPathFactory) -> Rig:
    d = tmp_path_factory.mktemp("rig")
    synth_rig.write_cameramodels(d)
    return Rig.load(d)


@pytest.fixture(scope="session")
def h():
    """The helpers above, for the test modules (tests/ is not a package)."""
    import types

    return types.SimpleNamespace(Obs=Obs, make_obs=make_obs, lost_obs=lost_obs, suture_points=suture_points)
