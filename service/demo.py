"""``suture-strain demo``: the whole chain offline, on synthetic data, in under 2 minutes.

1. render an oblique-suture stereo scene (``service.synthetic``, preset ``oblique``) to a lossless
   side-by-side video + ``truth.jsonl``, and chessboard captures through the same cameras;
2. calibrate the rig from the chessboard captures (``calib.cli.main``);
3. serve the video over Zenoh on loopback (a free port) in a ``serve`` subprocess;
4. a subscriber in another process (``python -m service.listen --format json``) receives the samples; this
   process prints the live strain beside the ground truth (strain in **percent** on screen);
5. a summary: frames ok / total, RMSE of the strain vs truth (percent points), latency.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``suture-strain demo``."""
    p.add_argument("--out", default=None, metavar="DIR", help="work directory (default: a new temporary one)")
    p.add_argument("--frames", type=int, default=90, help="frames of the synthetic scene (default %(default)s)")
    p.add_argument("--boards", type=int, default=12, help="chessboard captures for the calibration")
    p.add_argument("--preset", default="oblique", help="synthetic scenario preset (default %(default)s)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the scene")
    p.add_argument("--realtime", action="store_true", help="serve at the video's frame rate")


def _render(out: Path, args: argparse.Namespace) -> tuple[Path, Path, Any]:
    import cv2

    from service.synthetic import chessboard_poses, preset, render_chessboard_pair, write_scenario

    sc = preset(args.preset, n_frames=args.frames, seed=args.seed)
    paths = write_scenario(sc, out / "scene", layout="sbs", codec="FFV1")
    board, square_mm = (9, 6), 2.0
    rng = np.random.default_rng(args.seed)
    boards = out / "boards"
    boards.mkdir(parents=True, exist_ok=True)
    poses = chessboard_poses(sc.rig, args.boards, board=board, square_mm=square_mm, distance_mm=40.0, rng=rng)
    for i, T in enumerate(poses):
        left, right, _, _ = render_chessboard_pair(sc.rig, T, board=board, square_mm=square_mm, noise_grey=2.0,
                                                   rng=rng)
        cv2.imwrite(str(boards / f"left{i:03d}.png"), left)
        cv2.imwrite(str(boards / f"right{i:03d}.png"), right)
    video = next(Path(v) for v in paths.values() if Path(v).suffix.lower() in (".avi", ".mkv", ".mp4"))
    return Path(video), Path(paths["truth"]), (board, square_mm)


def run_demo(args: argparse.Namespace) -> int:
    """Run the demo; returns 0 when the chain ran end to end (whatever the accuracy, reported)."""
    t0 = time.monotonic()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="suture-strain-demo-"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"[demo] work directory {out}")
    video, truth_path, (board, square_mm) = _render(out, args)
    print(f"[demo] rendered {args.frames} frames + {args.boards} chessboard pairs ({time.monotonic() - t0:.1f} s)")

    from calib.cli import main as calib_main

    rig = out / "rig"
    rc = calib_main(["--left", str(out / "boards" / "left*.png"), "--right", str(out / "boards" / "right*.png"),
                     "--board", f"{board[0]}x{board[1]}", "--square-mm", str(square_mm), "--out", str(rig)])
    if rc != 0:
        print(f"[demo] calibration failed (exit {rc})")
        return rc
    print(f"[demo] calibrated ({time.monotonic() - t0:.1f} s)")

    truth = {}
    for line in truth_path.read_text().splitlines():
        t = json.loads(line)
        truth[int(t["frame"])] = t
    ep = f"tcp/127.0.0.1:{_free_port()}"
    py = sys.executable
    listener = subprocess.Popen([py, "-m", "service.listen", "--rig-id", "demo", "--connect", ep, "--format", "json",
                                 "--count", str(args.frames), "--timeout-s", "20", "--connect-timeout-s", "20"],
                                stdout=subprocess.PIPE, text=True)
    serve_cmd = [py, "-m", "service.cli", "serve", "--rig", str(rig), "--sbs", str(video), "--rig-id", "demo",
                 "--listen", ep, "--record", str(out / "served.jsonl")]
    if args.realtime:
        serve_cmd.append("--realtime")
    server = subprocess.Popen(serve_cmd)
    errs, lat_ms, n, n_ok = [], [], 0, 0
    print(f"{'frame':>6} {'status':<8} {'strain %':>9} {'truth %':>9} {'error %':>8}")
    try:
        assert listener.stdout is not None
        for line in listener.stdout:
            if not line.startswith("{"):
                continue
            s = json.loads(line)
            n += 1
            tr = truth.get(int(s.get("frame", -1)), {})
            true_pct = 100.0 * tr["strain"] if "strain" in tr else math.nan
            if s.get("status") == "ok" and s.get("strain") is not None:
                n_ok += 1
                err = 100.0 * s["strain"] - true_pct
                errs.append(err)
                shown = f"{100 * s['strain']:9.3f} {true_pct:9.3f} {err:+8.3f}"
            else:
                shown = f"{'-':>9} {true_pct:9.3f} {'':>8}  {s.get('reason', '')}"
            if s.get("t_receive_ns") and s.get("t_capture_ns"):
                lat_ms.append((s["t_receive_ns"] - s["t_capture_ns"]) / 1e6)
            if n % 10 == 1 or s.get("status") != "ok":
                print(f"{s.get('frame', -1):>6} {s.get('status', '?'):<8} {shown}")
        listener.wait(timeout=30)
        rc_serve = server.wait(timeout=30)
    finally:
        for p in (listener, server):
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=10)
    rmse = float(np.sqrt(np.mean(np.square(errs)))) if errs else math.nan
    print(f"[demo] summary: {n} samples received of {args.frames} frames, {n_ok} ok; "
          f"strain RMSE vs truth {rmse:.3f} percent points; "
          f"capture->receive latency p50 {np.median(lat_ms) if lat_ms else math.nan:.2f} ms "
          f"(includes processing); total {time.monotonic() - t0:.1f} s; serve exit {rc_serve}")
    return 0 if n > 0 and rc_serve == 0 else 1
