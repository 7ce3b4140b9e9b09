"""The ``suture-strain`` command line: ``measure``, ``calibrate``, ``serve``, ``listen``, ``demo``, ``render``.

A thin layer over the library. Units and frames (``docs/conventions.md``): lengths in mm (``_mm``) or px
(``_px``), time in s, strain a dimensionless fraction in files (0.002 = 0.2 %) and percent only in
human displays (progress, summary, plot, overlay); marker pixels are (x, y) in each view's own
coordinates with (0, 0) the centre of the top-left pixel; 3D points in the left camera frame.

Exit codes (README "Exit codes"): 0 success; 1 an output could not be written (disk full, device error: the
message names the file; every complete record before it is kept; ``service.outputs.OutputError`` and any other
``OSError``); 2 bad input (argparse errors and every other ``SutureStrainError``, reported as one line on stderr
naming the problem; nothing is written or truncated); 3 a calibration that failed its quality gate
(``calibrate``); 130 interrupted (Ctrl-C or SIGTERM; everything measured so far is in the output files).
Only this module configures logging (``-v`` / ``-q``).

Start-up: this module and what it imports at load time are standard library and light project modules
(``mono_core.errors``, ``mono_core.types``, ``service.argtypes``), so ``--help`` and a bad option answer at once;
a delegated subcommand's options come from its light arguments module (``calib.args``, ``service.serve_args``,
...: :data:`_DELEGATED`); numpy, OpenCV, mrcal, numba and Zenoh are imported by the command that runs
(``run_measure``, a delegated subcommand's run module). ``bench/bench_startup.py`` measures it.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import signal
import sys
import threading
import time
from collections.abc import Sequence

from mono_core.errors import InputError, SutureStrainError
from mono_core.types import SUBPIXEL_METHODS
from service.argtypes import add_max_strain_sigma_argument
from service.argtypes import non_negative_float as _non_negative_float
from service.argtypes import positive_float as _positive_float
from service.argtypes import positive_int as _positive_int
from service.argtypes import strain_fraction as _strain_fraction

__all__ = ["build_parser", "main"]

log = logging.getLogger("suture_strain")

PROG = "suture-strain"
EPILOG = ("Units: lengths in mm (or px where named), time in s; strain is a fraction in files "
          "(0.002 = 0.2 %) and percent on screen. Pixels are (x, y), (0, 0) = centre of the top-left pixel; "
          "3D points are in the left camera frame (x right, y down, z forward). See docs/conventions.md.")

# name -> (arguments module, add_arguments, run module, run, one-line help) of the delegated subcommands: the
# arguments module (standard library and light project modules only) is imported only when its subcommand is the
# one on the command line, the run module (numpy, OpenCV, mrcal, Zenoh, ...) only when the subcommand runs
_DELEGATED = {
    "calibrate": ("calib.args", "add_arguments", "calib.cli", "run",
                  "calibrate a stereo rig from chessboard captures (writes left/right.cameramodel)"),
    "serve": ("service.serve_args", "add_serve_arguments", "service.serve", "run_serve",
              "measure a live or recorded source and publish suture_strain/v1 over Zenoh"),
    "listen": ("service.listen", "add_listen_arguments", "service.listen", "run_listen",
               "subscribe to strain samples over Zenoh and print them"),
    "view": ("service.view", "add_view_arguments", "service.view", "run_view",
             "a live web page of the strain of one rig or all, fed by Zenoh (http://127.0.0.1:8080/)"),
    "demo": ("service.demo", "add_demo_arguments", "service.demo", "run_demo",
             "offline end-to-end demo on synthetic data (render, calibrate, serve, listen, summary)"),
}


# ---------------------------------------------------------------------------------------- types


def _marker_pair(text: str) -> tuple[int, int]:
    parts = text.split(",")
    try:
        i, j = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two marker indices I,J (0-based, along the suture), "
                                         f"got {text!r}") from None
    if i < 0 or j < 0 or i == j:
        raise argparse.ArgumentTypeError(f"expected two different marker indices >= 0, got {text!r}")
    return (min(i, j), max(i, j))


def _is_device_or_pipe(path: str) -> bool:
    import os
    import stat
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return False
    return stat.S_ISCHR(mode) or stat.S_ISFIFO(mode)


def _suffix(*suffixes: str, streams: bool = False):
    """An argparse type: a file name ending in ``suffixes`` (``streams``: or a device or pipe, /dev/stdout)."""
    def check(text: str) -> str:
        if streams and _is_device_or_pipe(text):
            return text
        if not text.lower().endswith(suffixes):
            raise argparse.ArgumentTypeError(f"expected a file name ending in {' or '.join(suffixes)}, got {text!r}")
        return text
    check.__name__ = "file" + "/".join(suffixes)
    return check


# ---------------------------------------------------------------------------------------- parser
def _add_measure_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_argument_group("source (SRC: a video file, an image glob in quotes such as 'dir/*.png', "
                               "or a camera index)")
    src.add_argument("--left", metavar="SRC", help="left (or only) view")
    src.add_argument("--right", metavar="SRC", help="right view (stereo; needs --left and --rig)")
    src.add_argument("--sbs", metavar="SRC", help="side-by-side stereo: left view in the left half, right view "
                                                    "in the right half (even width; needs --rig)")
    src.add_argument("--fps", type=_positive_float, metavar="F",
                     help="frame rate of image globs and of videos that state none (frames/s, default 30)")
    src.add_argument("--max-frames", type=_positive_int, metavar="N", help="stop after N frames")
    src.add_argument("--realtime", action="store_true",
                     help="pace a file source at its frame rate (as a live camera would deliver it)")
    p.add_argument("--rig", metavar="DIR",
                   help="calibrated rig directory (left.cameramodel, right.cameramodel); its image size must "
                        "match each view. Stereo: required. Mono: the left camera's model is used (the right one "
                        "is ignored) to undistort the marker positions, so lens distortion does not read as "
                        "strain: the strain is computed from undistorted positions (an ideal pinhole with the "
                        "model's principal point and focal (fx + fy) / 2), markers_px in the records stay as "
                        "measured in the source (distorted). Without it, mono strain includes the distortion")
    p.add_argument("--out", required=True, metavar="FILE.jsonl",
                   type=_suffix(".jsonl", ".json", ".ndjson", streams=True),
                   help="per-frame records, schema suture_strain/v1, one JSON object per line, flushed per frame "
                        "(or a device/pipe such as /dev/stdout); opened only once every output path is checked")
    ref = p.add_argument_group("reference (zero strain)")
    ref.add_argument("--tare-frames", type=_positive_int, default=10, metavar="N",
                     help="take the reference length from the first N frames with status ok (default 10)")
    ref.add_argument("--reference-length-mm", type=_positive_float, metavar="L",
                     help="unstrained length between the tracked markers (mm), instead of tare frames, e.g. marker "
                          "spacing x intervals. Stereo: the 3D length. Mono: needs --rig and --working-distance-mm; "
                          "the suture is assumed fronto-parallel (perpendicular to the optical axis) at distance Z, "
                          "as in the seed paper's set-up, and the reference is L x f / Z px with f the left "
                          "camera's focal length after undistortion; a 1 %% error in L or Z is a 1 %% strain error")
    ref.add_argument("--working-distance-mm", type=_positive_float, metavar="Z",
                     help="mono with --reference-length-mm: distance from the left camera centre to the "
                          "fronto-parallel suture, along the optical axis (mm)")
    ref.add_argument("--auto-retare", action="store_true",
                     help="when the tracker re-assigns marker identities after a loss, take a new tare reference "
                          "automatically (default: frames are 'lost' until a new tare: the suture may be loaded "
                          "then, and a strain relative to that state would read as the strain)")
    ref.add_argument("--plausible-strain", type=_strain_fraction, nargs=2, metavar=("LO", "HI"),
                     help="physically possible strain window, fractions (default -0.05 0.30 = -5 %% .. +30 %%): a "
                          "frame whose strain is outside it is 'lost' with the reason, never 'ok'; a given "
                          "--reference-length-mm/-px that disagrees with the measured length by more is refused "
                          "at the first frames (stereo always; mono with a given reference)")
    add_max_strain_sigma_argument(ref)  # shared with serve (service.argtypes)
    ref.add_argument("--reference-length-px", type=_positive_float, metavar="L",
                     help="mono only: reference visible length between the tracked markers (px); with --rig, px of "
                          "the undistorted image")
    trk = p.add_argument_group("tracking")
    trk.add_argument("--markers", type=_marker_pair, metavar="I,J",
                     help="measure between markers I and J (0-based along the suture, in the left view's order; "
                          "default: the outermost). --reference-length-mm is then the I..J length. Stereo: strain, "
                          "length, segment strains and the markers of the records are those of the I..J span (the "
                          "3D line is fitted to every marker)")
    trk.add_argument("--one-point", action="store_true",
                     help="mono: one end of the suture is fixed; the first chosen marker is taken as fixed at its "
                          "tare position (Martell et al. one-point tracking) instead of tracking both markers")
    trk.add_argument("--subpixel", choices=SUBPIXEL_METHODS, metavar="METHOD",
                     help="sub-pixel marker estimator: " + ", ".join(SUBPIXEL_METHODS)
                          + " (quadratic5 = the paper's eq. 3; default: the tracker's)")
    out = p.add_argument_group("more outputs")
    out.add_argument("--csv", metavar="FILE.csv", type=_suffix(".csv", streams=True),
                     help="scalar fields, one row per frame")
    out.add_argument("--plot", metavar="FILE.png", type=_suffix(".png"),
                     help="strain (%%) vs time (s) with the +-1 sigma band (drawn at the end; replaces an existing "
                          "file only once complete)")
    out.add_argument("--overlay", metavar="FILE.avi", type=_suffix(".avi"),
                     help="MJPG video with the line, numbered markers and the live strain (%%) (replaces an "
                          "existing file only once complete)")
    out.add_argument("--mcap", metavar="FILE.mcap", type=_suffix(".mcap"),
                     help="every record and its status events in an MCAP file (Foxglove, PlotJuggler; "
                          "see service.mcap_out)")


def _add_render_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", metavar="NAME",
                   help="scenario: paper, oblique, rigid or still (see service.synthetic); required unless "
                        "--condition")
    p.add_argument("--condition", metavar="NAME",
                   help="an adverse condition on the oblique motion, with ground truth (truth.jsonl also lists "
                        "the markers visible in each view): occlusion, leave_view, glare, motion_blur, defocus, "
                        "smoke, exposure, compress (MJPG at JPEG quality 20); see service.synthetic.conditions")
    p.add_argument("--randomize", type=int, metavar="SEED",
                   help="a randomised look drawn from SEED (thread material and colour, specular stripe, marker "
                        "ink and edges, tissue, vessels, blood, specular spots, vignetting, exposure, gamma; "
                        "see service.synthetic.look); the geometry and the truth are unchanged")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    p.add_argument("--frames", type=_positive_int, metavar="N", help="number of frames (default: the preset's)")
    p.add_argument("--layout", choices=("sbs", "pair", "png"), default="sbs",
                   help="sbs: one side-by-side video; pair: left and right videos; png: PNG sequences")
    p.add_argument("--codec", choices=("FFV1", "MJPG"),
                   help="video codec (default FFV1, lossless; --condition compress: MJPG)")
    p.add_argument("--mono", action="store_true", help="left view only (with --layout pair or png)")
    p.add_argument("--fps", type=_positive_float, default=30.0, metavar="F", help="frames/s (default 30)")
    p.add_argument("--noise-grey", type=_non_negative_float, metavar="G",
                   help="sensor noise, 1-sigma grey levels (0-255 scale)")
    p.add_argument("--seed", type=int, metavar="S", help="random seed of the scene")


def _delegated(name: str):
    """(add_arguments, run) of a delegated subcommand: ``add_arguments`` from its light arguments module, ``run`` a
    function that imports its run module when called. Import errors propagate (a broken install is a traceback
    naming the missing module, never a usage error)."""
    args_module, add, run_module, run, _ = _DELEGATED[name]
    add_arguments = getattr(importlib.import_module(args_module), add)

    def run_delegated(args: argparse.Namespace) -> int:
        return getattr(importlib.import_module(run_module), run)(args)

    run_delegated.__name__ = run_delegated.__qualname__ = f"{run_module}.{run}"
    return add_arguments, run_delegated


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; a delegated subcommand's own arguments are only loaded when it is ``command``."""
    p = argparse.ArgumentParser(prog=PROG, description="Strain of a marked surgical suture from a (stereo) "
                                "endoscope video, measured in real time.", epilog=EPILOG)
    verb = p.add_mutually_exclusive_group()
    verb.add_argument("-v", "--verbose", action="count", default=0, help="more log output (debug)")
    verb.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only, no progress")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    m = sub.add_parser("measure", help="measure strain from a video/image sequence/camera into JSONL",
                       description="Measure the strain of a marked suture, frame by frame. Mono (--left only): "
                                   "visible (in-image) strain, computed from undistorted marker positions when "
                                   "--rig gives the camera model. Stereo (--rig with --right or --sbs): total 3D "
                                   "strain.", epilog=EPILOG)
    _add_measure_arguments(m)
    m.set_defaults(func=run_measure)
    for name, (*_, help_) in _DELEGATED.items():
        sp = sub.add_parser(name, help=help_, description=help_, epilog=EPILOG)
        if name == command:
            add_arguments, run = _delegated(name)
            add_arguments(sp)
            sp.set_defaults(func=run)
    r = sub.add_parser("render", help="write a synthetic scenario (video + truth.jsonl + rig/) to disk",
                       description="Render a synthetic scenario of service.synthetic: video(s), ground truth "
                                   "JSONL (strain as a fraction, markers in mm and px) and the true rig.",
                       epilog=EPILOG)
    _add_render_arguments(r)
    r.set_defaults(func=run_render)
    return p


# ---------------------------------------------------------------------------------------- commands
class _Progress:
    """Frames done and rate on stderr, at most every ``every_s`` seconds."""

    def __init__(self, total: int | None, *, enabled: bool, every_s: float = 2.0) -> None:
        self.total, self.enabled, self.every_s = total, enabled, every_s
        self.t0 = self.last = time.monotonic()

    def update(self, done: int, summary) -> None:
        now = time.monotonic()
        if not self.enabled or now - self.last < self.every_s:
            return
        self.last = now
        rate = done / max(now - self.t0, 1e-9)
        of = f"/{self.total}" if self.total else ""
        counts = ", ".join(f"{k} {v}" for k, v in sorted(summary.counts.items()))
        print(f"{PROG}: {done}{of} frames, {rate:.1f} frames/s ({counts})", file=sys.stderr, flush=True)


_MEASURE_OUTPUTS = (("out", "--out", "jsonl"), ("csv", "--csv", "csv"), ("plot", "--plot", "plot"),
                    ("overlay", "--overlay", "overlay"), ("mcap", "--mcap", "mcap"))


def _check_measure_outputs(args: argparse.Namespace) -> None:
    """Every output path of ``measure`` checked before anything is opened (``service.outputs``)."""
    from service.outputs import check_output_paths

    check_output_paths([(option, kind, getattr(args, attr, None)) for attr, option, kind in _MEASURE_OUTPUTS],
                       inputs=(args.left, args.right, args.sbs))


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM behaves like Ctrl-C (KeyboardInterrupt) while measuring, so every writer is closed cleanly."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_measure(args: argparse.Namespace) -> int:
    """The ``measure`` subcommand (see ``suture-strain measure --help``)."""
    from service.outputs import OutputError, Outputs
    from service.pipeline import check_pipeline_options, pipeline_from_args
    from service.sources import open_source
    from service.warmup import preload, warm_up

    if args.plausible_strain is not None:
        from mono_core.strain import check_strain_window

        try:
            args.plausible_strain = check_strain_window(args.plausible_strain)
        except InputError as exc:
            raise InputError(f"--plausible-strain: {exc}") from None
    if args.sbs is not None and (args.left is not None or args.right is not None):
        raise InputError("--sbs excludes --left/--right")
    if args.right is not None and args.left is None:
        raise InputError("--right needs --left")
    if args.sbs is None and args.left is None:
        raise InputError("no source: give --left SRC (mono), --left SRC --right SRC or --sbs SRC (stereo)")
    check_pipeline_options(stereo=args.right is not None or args.sbs is not None, rig_dir=args.rig,
                           reference_length_mm=args.reference_length_mm,
                           reference_length_px=args.reference_length_px,
                           working_distance_mm=args.working_distance_mm, one_point=args.one_point)
    _check_measure_outputs(args)  # before the source is opened: a bad --csv fails fast and destroys nothing
    # numba and the per-frame modules are imported in a thread while the source opens (its decoder releases the GIL)
    loading = preload(stereo=args.right is not None or args.sbs is not None)
    with open_source(left=args.left, right=args.right, sbs=args.sbs, fps=args.fps, realtime=args.realtime) as src:
        loading.join()
        name = (args.sbs or args.left) if args.right is None else f"{args.left} + {args.right}"
        pipe = pipeline_from_args(args, src)   # shared with ``serve``: rig/camera model, size check, options
        if src.live or args.realtime:  # frames come in real time: the kernels ready before the first one
            warm_up(stereo=src.stereo)
        # else a file waits for its reader: its first frame loads the kernels it needs (fewer than a warm-up's three
        # image layouts, and no scene to render: the first record 0.4-0.45 s sooner, bench/bench_startup.py)
        outs = Outputs(out=args.out, csv_path=args.csv, plot=args.plot, overlay=args.overlay, fps=src.fps,
                       title=f"suture strain: {name}", inputs=(args.left, args.right, args.sbs),
                       options={"out": "--out", "csv_path": "--csv", "plot": "--plot", "overlay": "--overlay"})
        mcap = None
        if args.mcap:
            from service.mcap_out import McapMeasureOutput

            try:
                mcap = McapMeasureOutput(args.mcap, source=name)
            except BaseException:
                outs.close()
                raise
        total = src.frame_count
        if args.max_frames is not None:
            total = args.max_frames if total is None else min(total, args.max_frames)
        progress = _Progress(total, enabled=not args.quiet)
        interrupted = False
        failed: list[str] = []
        try:
            with _sigterm_as_interrupt():
                for frame in src:
                    record = pipe.process(frame)
                    outs.write(frame, record)
                    if mcap is not None:
                        mcap.write(record)
                    done = frame.index + 1
                    progress.update(done, pipe.summary())
                    if args.max_frames is not None and done >= args.max_frames:
                        break
        except KeyboardInterrupt:
            interrupted = True
        except OutputError as exc:  # a full disk: stop, keep what is written, say which file
            failed.append(str(exc))
        finally:
            try:
                outs.close()
            except OutputError as exc:
                failed.append(str(exc))
            if mcap is not None:
                try:
                    if interrupted or failed:
                        mcap.close(end="stopped", reason="interrupted" if interrupted else failed[0])
                    else:
                        mcap.close()
                except SutureStrainError as exc:  # the MCAP file could not be written
                    failed.append(str(exc))
        summary = pipe.summary()
        ended = src.end_reason
    if not args.quiet:
        print(f"{PROG}: {summary.describe()}", file=sys.stderr)
        if not failed:
            print(f"{PROG}: wrote {args.out}", file=sys.stderr)
    if ended:
        print(f"{PROG}: warning: {ended}; every frame before it was measured and written", file=sys.stderr)
    if failed:
        for why in dict.fromkeys(failed):  # the same failure may come from the write and from the close
            print(f"{PROG} measure: error: {why}", file=sys.stderr)
        return OutputError.exit_code
    if interrupted:
        print(f"{PROG}: interrupted; {summary.frames} frames written to {args.out}", file=sys.stderr)
        return 130
    return 0


def run_render(args: argparse.Namespace) -> int:
    """The ``render`` subcommand: ``service.synthetic.write_scenario``."""
    from service.synthetic import Look, condition_scenario, preset, write_scenario

    overrides = {}
    if args.noise_grey is not None:
        overrides["noise_grey"] = args.noise_grey
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.randomize is not None:
        overrides["look"] = Look.random(args.randomize)
    if args.condition is not None:
        if args.preset not in (None, "oblique"):
            raise InputError(f"--condition is on the oblique motion; it does not go with --preset {args.preset}")
        sc = condition_scenario(args.condition, fps=args.fps, n_frames=args.frames, **overrides)
    elif args.preset is None:
        raise InputError("render needs --preset NAME or --condition NAME")
    else:
        sc = preset(args.preset, fps=args.fps, n_frames=args.frames, **overrides)
    if args.mono and args.layout == "sbs":
        raise InputError("--mono needs --layout pair or png (a side-by-side video has two views)")
    quality = getattr(sc.condition, "jpeg_quality", None)
    if quality is not None and (args.codec == "FFV1" or args.layout == "png"):
        raise InputError(f"--condition {args.condition} is an MJPG video: it needs --codec MJPG (the default) "
                         "and --layout sbs or pair")
    codec = args.codec or ("MJPG" if quality is not None else "FFV1")
    t0 = time.monotonic()
    paths = write_scenario(sc, args.out, layout=args.layout, codec=codec,
                           views=("left",) if args.mono else ("left", "right"), jpeg_quality=quality)
    if not args.quiet:
        for key, path in sorted(paths.items()):
            print(f"{PROG}: {key}: {path}", file=sys.stderr)
        what = f"condition {args.condition!r}" if args.condition else f"preset {args.preset!r}"
        if sc.look is not None:
            print(f"{PROG}: {sc.look.describe()}", file=sys.stderr)
        print(f"{PROG}: rendered {sc.n_frames} frames of {what} in "
              f"{time.monotonic() - t0:.1f} s", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------------------- main
def _command_of(argv: Sequence[str]) -> str | None:
    for a in argv:
        if not a.startswith("-"):
            return a
    return None


def _configure_logging(verbose: int, quiet: bool) -> logging.Handler:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose else logging.INFO)
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_suture_strain", False):
            root.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(name)s: %(levelname)s: %(message)s"))
    handler._suture_strain = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(level)
    for noisy in ("matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(max(level, logging.WARNING))
    return handler


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``suture-strain`` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_of(argv))
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return int(exc.code or 0)
    handler = _configure_logging(args.verbose, args.quiet)
    try:
        return int(args.func(args) or 0)
    except SutureStrainError as exc:
        print(f"{PROG} {args.command}: error: {exc}", file=sys.stderr)
        return int(getattr(exc, "exit_code", 2))  # 2 bad input; service.outputs.OutputError 1
    except KeyboardInterrupt:
        print(f"{PROG} {args.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # the environment failed (disk full, device gone): one line, not a traceback
        print(f"{PROG} {args.command}: error: {exc}", file=sys.stderr)
        return 1
    finally:  # called in-process (tests, embedding): no handler left on a stream the caller may close
        logging.getLogger().removeHandler(handler)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
