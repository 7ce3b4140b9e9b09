"""``suture-strain demo``: the whole chain offline, on synthetic data, well under 2 minutes on 2 cores.

1. render, in ``--workers`` processes (default 2): chessboard captures through the synthetic endoscope
   (each view's corners detected right there with :func:`calib.detect.detect_corners`, the detector
   ``calibrate`` uses) and an oblique-suture stereo scene (``service.synthetic``) as side-by-side BMP
   frames (lossless; a FFV1 video costs ~0.17 s per 2560x1024 frame to encode and ~0.14 s to decode,
   more than the measurement itself) + ``truth.jsonl``;
2. calibrate the rig from the captures (``calib.cli.main`` with the detected corners as its corners cache),
   while the workers go on rendering the scene;
3. serve the frames over Zenoh on loopback (a free port) in a ``serve`` subprocess that holds the first
   frame until this process's subscriber matches (``--wait-subscriber``): no sample is lost;
4. this process (a subscriber in another process than the service) prints the live strain beside the
   ground truth (strain in **percent** on screen);
5. a summary: samples published / received, ok / lost / other, strain RMSE and max error vs truth,
   fraction within 2 sigma, calibration RMS, latency p50 / p99, time per stage.

The default scene (150 frames = 5 s at 30 frames/s) is the ``oblique`` preset squeezed into the frames
given: 1 s at rest (the tare), then strain trapezoids to 1 % and 2 % while the suture sweeps 15 -> 55 ->
15 degrees out of the image plane, translates and changes depth (:func:`demo_scenario`).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mono_core.errors import InputError
from service.argtypes import positive_int as _positive_int

if TYPE_CHECKING:  # numpy and the process pool are imported by the functions that run: `demo --help` stays light
    from concurrent.futures import Future

    import numpy as np

log = logging.getLogger(__name__)

#: Strain levels of the demo's trapezoids (fractions).
DEMO_LEVELS = (0.01, 0.02)
#: Chessboard of the calibration captures: inner corners (cols, rows), square side (mm), distance (mm).
BOARD, SQUARE_MM, BOARD_DISTANCE_MM = (9, 6), 2.0, 40.0
BOARD_NOISE_GREY = 2.0
_PRESET_LEAD_S = 1.0  # the presets' rest at the start (the tare)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``suture-strain demo``."""
    p.add_argument("--out", default=None, metavar="DIR", help="work directory (default: a new temporary one)")
    p.add_argument("--frames", type=_positive_int, default=150,
                   help="frames of the synthetic scene (default %(default)s = 5 s at 30 frames/s)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the scene (default %(default)s)")
    p.add_argument("--boards", type=_positive_int, default=8,
                   help="chessboard captures for the calibration (default %(default)s; calibrate needs >= 6)")
    p.add_argument("--preset", default="oblique",
                   help="synthetic scenario preset (default %(default)s, fitted to --frames; others are truncated)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the scene")
    p.add_argument("--workers", type=_positive_int, default=min(2, os.cpu_count() or 1),
                   help="rendering processes (default %(default)s)")
    p.add_argument("--print-every", type=_positive_int, default=5,
                   help="print every N-th sample (and every sample that is not ok)")
    p.add_argument("--realtime", action="store_true", help="serve at the scene's frame rate")
    p.add_argument("--keep-frames", action="store_true", help="keep the rendered frames (BMP, 7.9 MB each)")
    p.add_argument("--summary-json", default=None, metavar="FILE", help="also write the summary as JSON")


# ------------------------------------------------------------------------------------------ the scene
def demo_scenario(preset_name: str, *, frames: int, fps: float, seed: int) -> Any:
    """The demo's scenario: ``oblique`` with its strain cycle and angle sweep fitted to ``frames``.

    After the preset's 1 s at rest, the remaining time holds two trapezoids (1 %, 2 %): holds of
    8 % of that time each, ramps in the rest; the preset's angle sweep (15 -> 55 -> 15 deg), depth
    change and translation span the whole sequence. Other presets are their own, truncated.

    Raises
    ------
    InputError
        If the oblique scene is shorter than 1.5 s (no room for a strain cycle after the tare).
    """
    from service.synthetic import preset

    if preset_name != "oblique":
        return preset(preset_name, fps=fps, n_frames=frames, seed=seed)
    rest_s = (frames - 1) / fps - _PRESET_LEAD_S
    if rest_s < 0.5:
        raise InputError(f"--frames {frames} at {fps:g} frames/s: need at least {math.ceil(1.5 * fps) + 1} frames "
                         "(1 s at rest for the tare, then a strain cycle)")
    hold_s = 0.08 * rest_s
    rate = 2.0 * sum(DEMO_LEVELS) / (rest_s - 4.0 * hold_s)
    return preset("oblique", fps=fps, n_frames=frames, seed=seed, levels=DEMO_LEVELS, hold_s=hold_s,
                  rate_per_s=rate)


_scene_cache: dict[tuple, Any] = {}


def _scene(key: tuple) -> Any:
    if key not in _scene_cache:
        name, frames, fps, seed = key
        _scene_cache[key] = demo_scenario(name, frames=frames, fps=fps, seed=seed)
    return _scene_cache[key]


def _worker_init() -> None:
    import cv2

    cv2.setNumThreads(1)  # one core per worker; the pool is the parallelism
    logging.basicConfig(level=logging.WARNING)


def _render_frames(key: tuple, frames: list[int], frames_dir: str) -> list[dict[str, Any]]:
    """Render frames as side-by-side BMPs; returns their truth records (worker process)."""
    import cv2
    import numpy as np

    from service.synthetic import render_frame

    sc = _scene(key)
    out = []
    for i in frames:
        fr = render_frame(sc, i)
        if not cv2.imwrite(os.path.join(frames_dir, f"{i:06d}.bmp"), np.hstack([fr.left, fr.right])):
            raise OSError(f"cannot write a frame into {frames_dir}")
        rec = fr.truth.to_dict()
        rec["frame"] = i
        out.append(rec)
    return out


def _render_board_view(key: tuple, T_left_board: np.ndarray, i: int, view: str,
                       boards_dir: str) -> tuple[str, np.ndarray | None]:
    """Render one chessboard view, write it (PNG), detect its corners (worker process)."""
    import cv2
    import numpy as np

    from calib.detect import detect_corners
    from service.synthetic import render_chessboard

    rig = _scene(key).rig
    T = T_left_board if view == "left" else rig.T_right_left @ T_left_board
    rng = np.random.default_rng([key[3], i, 0 if view == "left" else 1])
    img = render_chessboard(getattr(rig, view), T, board=BOARD, square_mm=SQUARE_MM, noise_grey=BOARD_NOISE_GREY,
                            rng=rng)
    path = os.path.join(boards_dir, f"{view}{i:03d}.png")
    cv2.imwrite(path, img)
    det = detect_corners(img, BOARD)
    return path, (det.corners_px if det.ok else None)


# ------------------------------------------------------------------------------------------ the summary
@dataclass(frozen=True)
class DemoSummary:
    """The numbers the demo ends with (strain errors in percent points)."""

    frames: int
    published: int | None
    received: int
    ok: int
    lost: int
    other: int
    by_status: dict[str, int]
    rmse_pct: float
    max_abs_error_pct: float
    within_2sigma: float
    calibration_rms_px: float | None
    latency_capture_p50_ms: float
    latency_capture_p99_ms: float
    latency_publish_p50_ms: float
    latency_publish_p99_ms: float
    serve_exit: int | None
    stage_s: dict[str, float]
    total_s: float

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def summarise(samples: list[dict[str, Any]], truth: dict[int, dict[str, Any]], *, frames: int,
              published: int | None, calibration_rms_px: float | None = None, serve_exit: int | None = None,
              stage_s: dict[str, float] | None = None, total_s: float = math.nan) -> DemoSummary:
    """Compare received samples with the ground truth.

    Parameters
    ----------
    samples : list of dict
        Received strain samples (``frame``, ``status``, ``strain``, ``strain_sigma`` fractions, times in ns).
    truth : dict
        Frame index -> truth record (``strain`` fraction).
    """
    import numpy as np

    errs, sig = [], []
    n_ok = n_lost = 0
    by_status: dict[str, int] = {}
    lat_c, lat_p = [], []
    for s in samples:
        st = s.get("status")
        by_status[str(st)] = by_status.get(str(st), 0) + 1
        n_ok += st == "ok"
        n_lost += st == "lost"
        tr = truth.get(int(s.get("frame", -1)))
        if st == "ok" and s.get("strain") is not None and tr is not None:
            errs.append(100.0 * (s["strain"] - tr["strain"]))
            sig.append(100.0 * s["strain_sigma"] if s.get("strain_sigma") is not None else math.nan)
        if s.get("t_receive_ns") and s.get("t_capture_ns"):
            lat_c.append((s["t_receive_ns"] - s["t_capture_ns"]) / 1e6)
        if s.get("t_receive_ns") and s.get("t_publish_ns"):
            lat_p.append((s["t_receive_ns"] - s["t_publish_ns"]) / 1e6)
    e, sg = np.asarray(errs), np.asarray(sig)

    def pct(a: list[float], q: float) -> float:
        return float(np.percentile(a, q)) if a else math.nan

    has_sig = np.isfinite(sg)
    return DemoSummary(
        frames=frames, published=published, received=len(samples), ok=n_ok, lost=n_lost,
        other=len(samples) - n_ok - n_lost, by_status=dict(sorted(by_status.items())),
        rmse_pct=float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan,
        max_abs_error_pct=float(np.max(np.abs(e))) if e.size else math.nan,
        within_2sigma=float(np.mean(np.abs(e[has_sig]) <= 2.0 * sg[has_sig])) if has_sig.any() else math.nan,
        calibration_rms_px=calibration_rms_px,
        latency_capture_p50_ms=pct(lat_c, 50), latency_capture_p99_ms=pct(lat_c, 99),
        latency_publish_p50_ms=pct(lat_p, 50), latency_publish_p99_ms=pct(lat_p, 99),
        serve_exit=serve_exit, stage_s=dict(stage_s or {}), total_s=total_s)


def format_summary(s: DemoSummary) -> str:
    """The human summary (strain in percent points)."""
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in s.stage_s.items())
    match = "all received" if s.published == s.received else "SAMPLES MISSING"
    others = ", ".join(f"{k} {v}" for k, v in s.by_status.items() if k not in ("ok", "lost")) or "none"
    return "\n".join([
        "[demo] ---------------------------------------------------------------- summary",
        f"[demo] samples: {s.published} published, {s.received} received ({match}) of {s.frames} frames",
        f"[demo] status:  {s.ok} ok, {s.lost} lost, {s.other} other ({others})",
        f"[demo] strain vs truth: RMSE {s.rmse_pct:.3f} %, max |error| {s.max_abs_error_pct:.3f} % "
        f"(percent points of strain), {100 * s.within_2sigma:.0f} % of ok frames within 2 sigma",
        f"[demo] calibration: RMS {s.calibration_rms_px:.3f} px per point" if s.calibration_rms_px is not None
        else "[demo] calibration: RMS unknown",
        f"[demo] latency: capture -> receive p50 {s.latency_capture_p50_ms:.1f} / p99 "
        f"{s.latency_capture_p99_ms:.1f} ms "
        f"(includes processing); publish -> receive p50 {s.latency_publish_p50_ms:.2f} / "
        f"p99 {s.latency_publish_p99_ms:.2f} ms",
        f"[demo] time: {stages}; total {s.total_s:.1f} s; serve exit {s.serve_exit}",
    ])


LIVE_HEADER = (f"{'frame':>6} {'t_s':>6} {'status':<7} {'strain %':>9} {'true %':>8} {'error %':>8} {'sigma %':>8}"
               f"  {'angle':>5}")


def format_live_row(s: dict[str, Any], tr: dict[str, Any] | None) -> str:
    """One live line: measured strain beside the truth, in percent."""
    true_pct = 100.0 * tr["strain"] if tr else math.nan
    head = f"{s.get('frame', -1):>6} {s.get('t_s') or 0.0:6.2f} {s.get('status', '?'):<7}"
    if s.get("status") == "ok" and s.get("strain") is not None:
        sigma = s.get("strain_sigma")
        sig = f"{100 * sigma:8.3f}" if sigma is not None else f"{'-':>8}"
        ang = f"{tr['angle_deg']:5.1f}" if tr else ""
        return (f"{head} {100 * s['strain']:9.3f} {true_pct:8.3f} {100 * s['strain'] - true_pct:+8.3f} {sig}"
                f"  {ang}")
    return f"{head} {'-':>9} {true_pct:8.3f} {'':>8} {'':>8}  {s.get('reason', '')}"


# ------------------------------------------------------------------------------------------ the run
def _calibrate(boards_dir: Path, detections: list[tuple[str, np.ndarray | None]], rig_dir: Path,
               size: tuple[int, int]) -> int:
    from calib.cli import main as calib_main
    from calib.io import write_corners_cache

    cache = boards_dir / "corners.vnl"
    write_corners_cache(cache, detections)
    return calib_main(["--corners-cache", str(cache), "--left", str(boards_dir / "left*.png"),
                       "--right", str(boards_dir / "right*.png"), "--imagersize", f"{size[0]}x{size[1]}",
                       "--board", f"{BOARD[0]}x{BOARD[1]}", "--square-mm", str(SQUARE_MM), "--out", str(rig_dir)])


def run_demo(args: argparse.Namespace) -> int:
    """Run the demo; returns 0 when the chain ran end to end and every published sample was received."""
    import numpy as np

    from service.synthetic import chessboard_poses

    t0 = time.monotonic()
    stage: dict[str, float] = {}
    temp = args.out is None
    out = Path(tempfile.mkdtemp(prefix="suture-strain-demo-")) if temp else Path(args.out)
    frames_dir, boards_dir, rig_dir = out / "frames", out / "boards", out / "rig"
    for d in (frames_dir, boards_dir):
        d.mkdir(parents=True, exist_ok=True)
    for old in frames_dir.glob("*.bmp"):  # a re-used --out: never serve stale frames
        old.unlink()
    key = (args.preset, int(args.frames), float(args.fps), int(args.seed))
    sc = demo_scenario(args.preset, frames=args.frames, fps=args.fps, seed=args.seed)
    print(f"[demo] work directory {out}")
    print(f"[demo] scene: {sc.name}, {sc.n_frames} frames at {sc.fps:g} frames/s, strain 0 .. "
          f"{100 * float(np.max(sc.strain)):.1f} %, angle {min(sc.angle_deg(i) for i in (0, sc.n_frames // 2)):.0f} .. "
          f"{max(sc.angle_deg(i) for i in range(0, sc.n_frames, 5)):.0f} deg; {args.boards} chessboard pairs; "
          f"{args.workers} rendering processes", flush=True)
    poses = chessboard_poses(sc.rig, args.boards, board=BOARD, square_mm=SQUARE_MM, distance_mm=BOARD_DISTANCE_MM,
                             rng=np.random.default_rng(args.seed))
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=args.workers, mp_context=mp.get_context("spawn"), initializer=_worker_init)
    try:
        board_futs: list[Future] = [pool.submit(_render_board_view, key, T, i, v, str(boards_dir))
                                    for i, T in enumerate(poses) for v in ("left", "right")]
        chunk = max(1, min(10, math.ceil(args.frames / (4 * args.workers))))
        frame_futs = [pool.submit(_render_frames, key, list(range(a, min(a + chunk, args.frames))), str(frames_dir))
                      for a in range(0, args.frames, chunk)]
        detections = [f.result() for f in board_futs]
        stage["boards"] = time.monotonic() - t0
        n_found = sum(c is not None for _, c in detections)
        print(f"[demo] rendered {args.boards} chessboard pairs, corners found in {n_found} of {2 * args.boards} views "
              f"({stage['boards']:.1f} s)", flush=True)
        t = time.monotonic()
        rc = _calibrate(boards_dir, detections, rig_dir, (sc.rig.left.width_px, sc.rig.left.height_px))
        stage["calibrate"] = time.monotonic() - t
        if rc != 0:
            print(f"[demo] calibration failed (exit {rc})")
            return rc
        cal = json.loads((rig_dir / "calibration.json").read_text())
        cal_rms = cal.get("rms_per_point_px")
        print(f"[demo] calibrated: RMS {cal_rms:.3f} px per point, baseline {cal.get('baseline_mm', math.nan):.3f} mm "
              f"(true {sc.rig.baseline_mm:g}) ({stage['calibrate']:.1f} s)", flush=True)
        t = time.monotonic()
        truth: dict[int, dict[str, Any]] = {}
        for f in frame_futs:
            for rec in f.result():
                truth[rec["frame"]] = rec
        stage["render_wait"] = time.monotonic() - t
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    with open(out / "truth.jsonl", "w", encoding="utf-8") as ft:
        for i in sorted(truth):
            ft.write(json.dumps(truth[i]) + "\n")
    print(f"[demo] rendered {len(truth)} frames ({time.monotonic() - t0:.1f} s since start)", flush=True)

    summary = _serve_and_watch(args, out, rig_dir, frames_dir, truth, stage, t0, cal_rms)
    if not args.keep_frames:
        shutil.rmtree(frames_dir, ignore_errors=True)
    print(format_summary(summary), flush=True)
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps(summary.to_dict(), indent=1))
    ok = summary.serve_exit == 0 and summary.received > 0 and summary.published == summary.received
    return 0 if ok else 1


def _serve_and_watch(args: argparse.Namespace, out: Path, rig_dir: Path, frames_dir: Path,
                     truth: dict[int, dict[str, Any]], stage: dict[str, float], t0: float,
                     cal_rms: float | None) -> DemoSummary:
    from service.client import StrainClient

    ep = f"tcp/127.0.0.1:{_free_port()}"
    cmd = [sys.executable, "-m", "service.cli", "serve", "--rig", str(rig_dir), "--sbs", str(frames_dir / "*.bmp"),
           "--fps", f"{args.fps:g}", "--rig-id", "demo", "--listen", ep, "--record", str(out / "served.jsonl"),
           "--wait-subscriber", "--wait-timeout-s", "30"]
    if args.realtime:
        cmd.append("--realtime")
    t = time.monotonic()
    server = subprocess.Popen(cmd)
    samples: list[dict[str, Any]] = []
    stopped: dict[str, Any] = {}
    lock = threading.Lock()
    arrived = threading.Condition(lock)
    print(LIVE_HEADER, flush=True)

    def on_sample(s: dict[str, Any]) -> None:
        with arrived:
            samples.append(s)
            n = len(samples)
            arrived.notify_all()
        if n % args.print_every == 1 or args.print_every == 1 or s.get("status") != "ok":
            print(format_live_row(s, truth.get(int(s.get("frame", -1)))), flush=True)

    def on_status(ev: dict[str, Any]) -> None:
        if ev.get("event") in ("stopped", "no_subscriber", "error", "frame_error"):
            print(f"[demo] status {ev.get('event')}: "
                  + json.dumps({k: v for k, v in ev.items() if k not in ("schema", "t_ns", "t_receive_ns")}),
                  flush=True)
        if ev.get("event") == "stopped":
            with arrived:
                stopped.update(ev)
                arrived.notify_all()

    rc_serve = None
    try:
        # the serve peer starts listening in ~1-2 s; the client waits for it (connect timeout)
        with StrainClient("demo", [ep], connect_timeout_s=20.0) as client:
            client.subscribe(on_status, topic="status")
            client.subscribe(on_sample)  # serve --wait-subscriber starts when this one matches
            with arrived:
                while not stopped and server.poll() is None:
                    arrived.wait(0.2)
                # 'stopped' is sent after the last sample was put; give the wire a moment
                deadline = time.monotonic() + 5.0
                while stopped and len(samples) < int(stopped.get("published_samples", 0)) \
                        and time.monotonic() < deadline:
                    arrived.wait(0.1)
            rc_serve = server.wait(timeout=30)
    finally:
        if server.poll() is None:
            server.terminate()
            try:
                server.wait(timeout=10)
            except subprocess.TimeoutExpired:
                server.kill()
                server.wait()
    stage["serve"] = time.monotonic() - t
    with lock:
        got = sorted(samples, key=lambda s: s.get("seq", 0))
    published = int(stopped["published_samples"]) if "published_samples" in stopped else None
    return summarise(got, truth, frames=args.frames, published=published, calibration_rms_px=cal_rms,
                     serve_exit=rc_serve, stage_s=stage, total_s=time.monotonic() - t0)
