"""The ``curved`` preset: exact arc lengths, the shapes it promises, and a rendered thread along its curve."""

import numpy as np
import pytest

from mono_core.errors import InputError
from service.synthetic import PRESET_NAMES, preset, render_view
from service.synthetic.curved import SHAPES, CurvedScenario, curve_truth


def _dense_arc(sc, frame, u0, u1, n=20001):
    p = sc.material_points_mm(frame, np.linspace(u0, u1, n))
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def test_registered():
    assert "curved" in PRESET_NAMES
    sc = preset("curved")
    assert isinstance(sc, CurvedScenario) and sc.name == "curved" and sc.n_frames == 241
    with pytest.raises(InputError, match="shape"):
        preset("curved", shape="loop")


@pytest.mark.parametrize("shape", SHAPES)
def test_arc_length_is_material(shape):
    """The arc length between markers is (1 + strain) x the rest spacing (a dense polyline agrees to 1e-6 mm)
    and the chord is shorter; every segment carries the applied strain."""
    sc = preset("curved", shape=shape)
    for frame in (0, 60, 140):
        ct = curve_truth(sc, frame)
        s = sc.strain[frame]
        assert ct.arc_mm == pytest.approx(40.0 * (1 + s), abs=1e-9)
        assert _dense_arc(sc, frame, 0.0, 40.0) == pytest.approx(ct.arc_mm, abs=2e-6)
        for k in range(4):
            assert _dense_arc(sc, frame, 10.0 * k, 10.0 * (k + 1), 4001) == pytest.approx(
                ct.segment_arc_mm[k], abs=2e-6)
        np.testing.assert_allclose(ct.segment_strains, s, atol=1e-12)
        assert ct.chord_mm < ct.arc_mm - 1e-3
        m = sc.markers_mm(frame)
        assert ct.chord_mm == pytest.approx(np.linalg.norm(m[-1] - m[0]))


def test_bow_straightens_with_load():
    """1.5 mm bow at rest, 0.15 mm at 1 %: the chord grows by more than the material strain (the error a chord
    strain makes), by about 8 b^2 / (3 L) ... as the bow shrinks."""
    sc = preset("curved", shape="bow")
    i_rest, i_load = 0, int(np.argmax(sc.strain))
    assert sc.strain[i_load] == pytest.approx(0.01)
    assert sc.amplitude_mm[i_rest] == pytest.approx(1.5) and sc.amplitude_mm[i_load] == pytest.approx(0.15)
    # sagitta of the thread (both ends) from its chord
    u0, u1 = sc.spec.u_range_mm
    for i, b in ((i_rest, 1.5), (i_load, 0.15)):
        p = sc.material_points_mm(i, np.linspace(u0, u1, 2001))
        c = p[-1] - p[0]
        c /= np.linalg.norm(c)
        d = p - p[0]
        dev = np.linalg.norm(d - np.outer(d @ c, c), axis=1).max()
        assert dev == pytest.approx(b, rel=0.02)
    rest, load = curve_truth(sc, i_rest), curve_truth(sc, i_load)
    chord_strain = load.chord_mm / rest.chord_mm - 1
    assert chord_strain - load.strain > 0.001  # > 0.1 % too high


def test_edge_radius():
    sc = preset("curved", shape="edge")
    assert curve_truth(sc, 0).curvature_max_per_mm == pytest.approx(1 / 15.0, rel=1e-3)
    sc10 = preset("curved", shape="edge", radius_mm=10.0)
    assert curve_truth(sc10, 0).curvature_max_per_mm == pytest.approx(0.1, rel=1e-3)


def test_rendered_along_the_curve():
    """The rendered thread is dark-on-light along the projected curve: the markers are darker than the thread
    between them, at their projected centres (both views)."""
    sc = preset("curved", shape="edge", noise_grey=0.0, vessels=0, highlights=0)
    for view in ("left", "right"):
        img = render_view(sc, 0, view).astype(float)
        q = sc.rig.project(sc.markers_mm(0))[0 if view == "left" else 1]
        mid = sc.rig.project(sc.material_points_mm(0, np.array([5.0, 15.0, 25.0, 35.0])))[0 if view == "left" else 1]
        vm = np.array([img[int(round(y)), int(round(x))].sum() for x, y in q])
        vt = np.array([img[int(round(y)), int(round(x))].sum() for x, y in mid])
        assert vm.max() < vt.min() - 100
