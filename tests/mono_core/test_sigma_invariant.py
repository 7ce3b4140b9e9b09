"""An ``ok`` observation always carries a finite, positive ``sigma_px`` for every marker (downstream
uncertainty propagation relies on it); a frame where no honest sigma exists is ``lost`` with the reason."""

import numpy as np

from mono_core.tracker import SutureTracker
from service.synthetic import SyntheticRig, preset, render_view


def test_small_steep_views_never_give_ok_without_sigma():
    # 320x256 per eye: markers of 2-7 px, the profile between them sometimes too short for a noise estimate
    rig = SyntheticRig.endoscope(width_px=320, height_px=256, f_px=275.0)
    sc = preset("oblique", rig=rig, n_frames=300)
    trackers = {"left": SutureTracker(), "right": SutureTracker()}
    n_ok = 0
    for i in range(150, 240):
        for view, trk in trackers.items():
            obs = trk.update(render_view(sc, i, view))
            if obs.status == "ok":
                n_ok += 1
                assert np.isfinite(obs.sigma_px).all() and (obs.sigma_px > 0).all(), (i, view, obs.sigma_px)
                assert len(obs.sigma_px) == len(obs.markers_px)
            else:
                assert obs.reason  # never a silent failure
    assert n_ok > 20  # the check is not vacuous
