"""The preview JPEG (``serve --preview-hz``): its geometry, and that making it never holds up the caller."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from service.preview import PreviewEncoder, PreviewError, render_preview


def test_the_preview_is_reduced_and_its_markers_are_in_its_own_pixels():
    img = np.full((1024, 1280, 3), 90, np.uint8)
    markers = [[100.0, 200.0], [640.0, 512.0], [1279.0, 1023.0]]
    jpeg, scale, q, size = render_preview(img, markers, status="ok", width_px=640)
    assert scale == 0.5 and size == (640, 512)
    decoded = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (512, 640, 3)
    # pixel centres: (x + 0.5) * scale - 0.5, e.g. source 640 -> 319.75
    np.testing.assert_allclose(q, [[49.75, 99.75], [319.75, 255.75], [639.25, 511.25]], atol=1e-12)
    # the marker circles are drawn (yellow) where the markers are, not elsewhere
    yellowish = (decoded[..., 2] > 180) & (decoded[..., 1] > 180) & (decoded[..., 0] < 120)
    ys, xs = np.nonzero(yellowish)
    assert yellowish.sum() > 20
    near = np.min(np.hypot(xs[:, None] - np.array([49.75, 319.75, 639.25]),
                           ys[:, None] - np.array([99.75, 255.75, 511.25])), axis=1)
    assert np.percentile(near, 90) < 25  # circles (radius 4) and their numbers, beside each marker


def test_grey_images_are_accepted_and_a_small_view_is_not_enlarged():
    jpeg, scale, q, size = render_preview(np.zeros((100, 120), np.uint8), None, status="lost", width_px=640)
    assert scale == 1.0 and size == (120, 100) and q == []
    assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape == (100, 120, 3)


@pytest.mark.parametrize("bad", [np.zeros((10, 10, 3), np.float64), np.zeros((10, 10, 5), np.uint8),
                                 np.zeros((0, 10, 3), np.uint8)])
def test_an_image_that_cannot_be_encoded_is_a_preview_error(bad):
    with pytest.raises(PreviewError, match="expected an 8-bit grey or BGR image"):
        render_preview(bad, None, status="ok")


def test_offer_never_waits_for_a_slow_sink_and_skips_while_busy():
    gate = threading.Event()
    got: list[dict] = []

    def slow_sink(jpeg: bytes, meta: dict) -> None:
        gate.wait(5)  # held until the caller is done offering
        got.append(meta)

    enc = PreviewEncoder(1000.0, [slow_sink])
    img = np.full((1024, 1280, 3), 60, np.uint8)
    t_offer = []
    try:
        for i in range(200):
            t0 = time.perf_counter()
            enc.offer(img, {"frame": i, "t_s": i / 30, "status": "ok", "markers_px_left": [[10.0, 10.0]]},
                      seq=i, t_capture_ns=i)
            t_offer.append(time.perf_counter() - t0)
            time.sleep(0.002)
        # one preview in the works (stuck in the sink), at most one waiting: the rest skipped, none queued
        assert enc.skipped_busy >= 190
        assert max(t_offer) < 0.02 and np.median(t_offer) < 0.001  # s: a lock and a reference, no work
    finally:
        gate.set()
        enc.close()
    assert 1 <= len(got) <= 2 and got[0]["frame"] == 0 and got[0]["markers_px"] == [[4.75, 4.75]]
    assert got[0]["width_px"] == 640 and got[0]["schema"] == "suture_strain/preview/v1"


def test_the_rate_is_bounded_and_a_failing_frame_is_reported_once_then_the_previews_go_on():
    errors, made = [], []
    enc = PreviewEncoder(20.0, [lambda jpeg, meta: made.append(meta["frame"])], on_error=errors.append)
    good, bad = np.zeros((64, 80, 3), np.uint8), np.zeros((64, 80, 3), np.float32)
    try:
        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < 1.0:
            enc.offer(bad if 5 <= i < 40 else good, {"frame": i, "status": "ok"}, seq=i, t_capture_ns=0)
            i += 1
            time.sleep(0.002)
    finally:
        enc.close()
    assert 12 <= enc.made + enc.failed <= 22  # 20 previews/s for 1 s (+ the first one at t = 0)
    assert enc.failed >= 1 and len(errors) == 1 and "frame" in errors[0] and "8-bit" in errors[0]
    assert made and max(made) >= 40  # after the bad frames, previews again
