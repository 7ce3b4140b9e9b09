"""``suture-strain demo`` end to end, reduced (60 frames at 20 frames/s, 6 chessboard pairs): the summary is honest.

Every published sample must be received (the service waits for the subscriber), the counts must add up to
the frames, and the strain must match the renderer's ground truth within a tolerance taken from the scene:
the demo's smallest strain level is 1 %; an error of a tenth of it (0.1 % strain RMS) would make the
strain cycle unreadable, so the RMSE must stay below it, and no frame may be off by more than 0.3 %.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mono_core.errors import InputError
from service.demo import DEMO_LEVELS, demo_scenario, summarise

ROOT = Path(__file__).resolve().parents[2]


def test_demo_reduced_run_summary_is_honest(tmp_path):
    out, summary_path = tmp_path / "demo", tmp_path / "summary.json"
    frames = 60
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "demo", "--out", str(out), "--frames", str(frames), "--fps", "20",
         "--boards", "6", "--summary-json", str(summary_path)],
        capture_output=True, text=True, timeout=600, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    s = json.loads(summary_path.read_text())
    assert s["published"] == s["received"] == frames
    assert s["ok"] + s["lost"] + s["other"] == frames and sum(s["by_status"].values()) == frames
    assert s["by_status"].get("tare", 0) == 10  # the default tare: 10 frames at rest
    # 60 frames for the whole angle sweep = up to 2 deg per frame: tracking is lost at times, and says so
    assert s["ok"] >= 0.5 * (frames - 10)
    smallest_level_pct = 100 * min(DEMO_LEVELS)
    assert s["rmse_pct"] < 0.1 * smallest_level_pct
    assert s["max_abs_error_pct"] < 0.3 * smallest_level_pct
    assert s["within_2sigma"] >= 0.7  # the reported sigma is not hiding the errors
    assert s["calibration_rms_px"] < 0.1  # synthetic corners, noise 2 grey levels
    assert s["serve_exit"] == 0 and s["latency_publish_p50_ms"] < s["latency_capture_p50_ms"]
    served = [json.loads(x) for x in (out / "served.jsonl").read_text().splitlines()]
    assert [r["seq"] for r in served] == list(range(frames))  # the record file agrees
    assert "samples: 60 published, 60 received (all received)" in proc.stdout
    assert not (out / "frames").exists()  # the 7.9 MB frames are removed unless --keep-frames


def test_demo_scenario_fits_a_strain_cycle_into_the_frames():
    sc = demo_scenario("oblique", frames=150, fps=30.0, seed=1)
    assert sc.n_frames == 150
    assert sc.strain[:30].max() == 0.0  # 1 s at rest: the tare
    assert sc.strain.max() == pytest.approx(max(DEMO_LEVELS))
    assert sc.strain[-3:].max() < 1e-3  # back near zero at the end: a whole cycle
    angles = [sc.angle_deg(i) for i in range(0, 150, 5)]
    assert min(angles) < 20 and max(angles) > 50
    with pytest.raises(InputError, match="at least"):
        demo_scenario("oblique", frames=20, fps=30.0, seed=1)


def test_summarise_counts_and_errors():
    truth = {i: {"strain": 0.01, "angle_deg": 30.0} for i in range(4)}
    samples = [
        {"frame": 0, "status": "tare", "strain": None},
        {"frame": 1, "status": "ok", "strain": 0.0101, "strain_sigma": 0.0001},
        {"frame": 2, "status": "ok", "strain": 0.0097, "strain_sigma": 0.0001},
        {"frame": 3, "status": "lost", "strain": None},
    ]
    s = summarise(samples, truth, frames=4, published=4)
    assert (s.received, s.ok, s.lost, s.other, s.by_status) == (4, 2, 1, 1, {"lost": 1, "ok": 2, "tare": 1})
    assert s.rmse_pct == pytest.approx(((0.01 ** 2 + 0.03 ** 2) / 2) ** 0.5)
    assert s.max_abs_error_pct == pytest.approx(0.03)
    assert s.within_2sigma == 0.5  # 0.01 % <= 0.02 %, 0.03 % > 0.02 %
