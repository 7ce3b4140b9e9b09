"""A suture sliding fast along its own line, out of the view and back (``leave_view`` of issue 10, per view).

The ``leave_view`` condition compressed into 90 frames slides the thread by up to ~60 px per frame at half size
(120 px at full size), with accelerations of up to ~0.5 of the smallest marker gap per frame: far beyond the
tracker's search window (``search_px`` 10), so the constant-velocity prediction misses. Before the shift search
(``SutureTracker._shift_search``) the tracker lost every other frame there ("0 marker(s) measured (no dip fit;
correlation < 0.6)"), and its re-acquisitions took identities one marker off (errors of a whole gap with an ok
status). Rendered at 640x512 (seed 3: no constant was chosen on it; the figures of docs/conditions.md are the
full-size seed 0).
"""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.slow

evaluate = pytest.importorskip("service.synthetic.evaluate")

#: a marker off by a whole identity is off by a marker gap (>= ~35 px here); the localisation error is ~0.02 px
#: (0.3 px allows the few frames of the fastest slide, whose sigma_px is larger)
ID_TOL_PX = 0.3


def _band_centres(sc, frame):
    u = np.asarray(sc.spec.u_markers_mm, dtype=np.float64)
    half = 0.5 * sc.spec.marker_length_mm
    (al, ar), (bl, br) = (sc.rig.project(sc.material_points_mm(frame, u + d)) for d in (-half, half))
    return 0.5 * (al + bl), 0.5 * (ar + br)


def test_fast_slide_out_of_view_keeps_tracking_and_identities():
    from mono_core.tracker import SutureTracker
    from service.synthetic.render import frame_truth, render_view

    sc = evaluate.make_scenario("leave_view", seed=3, n_frames=90, scale=0.5)
    trackers = {v: SutureTracker() for v in ("left", "right")}
    misses, wrong, epochs, partial = [], [], set(), {"left": 0, "right": 0}
    for i in range(sc.n_frames):
        ft = frame_truth(sc, i)
        for v, truth, vis in zip(("left", "right"), _band_centres(sc, i), (ft.visible_left, ft.visible_right)):
            obs = trackers[v].update(render_view(sc, i, v))
            epochs.add((v, obs.epoch))
            partial[v] += int(3 <= int(np.sum(vis)) < sc.spec.n_markers)
            if not obs.ok:
                if int(np.sum(vis)) >= 3:
                    misses.append((i, v, obs.reason[:120]))
                continue
            err = (obs.markers_px - truth[obs.marker_ids]) @ obs.direction_px
            if np.any(np.abs(err) > ID_TOL_PX):
                wrong.append((i, v, obs.marker_ids.tolist(), np.round(err, 2).tolist()))
    # the slides do take end markers out of each view (with >= 3 left in it)
    assert min(partial.values()) >= 5, partial
    assert not wrong, wrong[:5]
    assert not misses, misses[:5]
    assert len(epochs) == 2, epochs  # one identity assignment per view: never re-assigned
