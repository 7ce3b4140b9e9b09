"""The options of ``suture-strain serve`` (:func:`add_serve_arguments`, :func:`add_live_output_arguments`) and the
defaults they show, in a module that imports no heavy library: ``service.cli`` builds the ``serve`` parser from it,
so that ``serve --help`` and a usage error answer without loading numpy, OpenCV or Zenoh; :mod:`service.serve`
imports it to run.
"""

from __future__ import annotations

import argparse

from service.argtypes import add_max_strain_sigma_argument
from service.argtypes import non_negative_float as _non_negative_float
from service.argtypes import positive_float as _positive_float
from service.argtypes import positive_int as _positive_int
from service.compute_sched import COMPUTE_NICE, COMPUTE_PRIORITIES
from service.zenoh_config import add_zenoh_arguments, seconds_or_forever

__all__ = [
    "DECODER_PRIORITIES",
    "DEFAULT_COMPUTE_CPUS",
    "DEFAULT_COMPUTE_PRIORITY",
    "DEFAULT_SERVICE_CPUS",
    "DEFAULT_CONNECT_TIMEOUT_S",
    "DEFAULT_HISTORY_S",
    "DEFAULT_STALL_TIMEOUT_S",
    "DEFAULT_WAIT_TIMEOUT_S",
    "add_live_output_arguments",
    "add_serve_arguments",
]

#: Seconds without a frame after which ``source_stalled`` is published.
DEFAULT_STALL_TIMEOUT_S = 2.0
#: Seconds ``--wait-subscriber`` waits for a subscriber before starting anyway.
DEFAULT_WAIT_TIMEOUT_S = 30.0
#: Seconds ``serve --connect`` waits for its router at start (client mode) before giving up.
DEFAULT_CONNECT_TIMEOUT_S = 10.0
#: Seconds of strain samples the advanced publisher keeps for late joiners and recovery.
DEFAULT_HISTORY_S = 10.0
#: ``serve --compute-priority`` / ``--compute-cpus`` (the measurement worker's threads) and ``--service-cpus``
#: (the serve process's own threads) defaults: on 2 or more CPUs the worker on all but the lowest-numbered one at
#: ``SCHED_IDLE``, the service on that one (publish -> receive p99 median 0.49 ms over 15 repeats at load 9-19,
#: 1.77 with the worker at normal priority, 4.38 with neither; docs/zenoh.md).
DEFAULT_COMPUTE_PRIORITY = "idle"
DEFAULT_COMPUTE_CPUS = "auto"
DEFAULT_SERVICE_CPUS = "auto"
#: CPU priorities of the thread that decodes the frames (:func:`service.sources.lower_thread_priority`).
DECODER_PRIORITIES = ("idle", "nice", "normal")


def add_serve_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``suture-strain serve`` (what they do: :mod:`service.serve`)."""
    p.add_argument(
        "--rig",
        required=True,
        metavar="RIGDIR",
        help="calibrated rig directory (left.cameramodel, right.cameramodel, calibration.json)",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--sbs", metavar="SRC", help="side-by-side stereo source: video file, image glob or camera index")
    src.add_argument("--left", metavar="SRC", help="left view source (with --right)")
    src.add_argument("--camera", type=int, metavar="N", help="camera index of the left (or side-by-side) camera")
    p.add_argument("--right", metavar="SRC", help="right view source (with --left)")
    p.add_argument("--camera-right", type=int, metavar="M", help="camera index of the right camera")
    p.add_argument(
        "--rig-id",
        required=True,
        metavar="NAME",
        help="rig name in the keys suture_strain/<NAME>/v1/... (letters, digits, _ . -)",
    )
    p.add_argument("--key-prefix", metavar="P", help="replace the key prefix suture_strain/<NAME>/v1")
    add_zenoh_arguments(p)
    p.add_argument(
        "--connect-timeout-s",
        type=seconds_or_forever,
        default=DEFAULT_CONNECT_TIMEOUT_S,
        metavar="S",
        help="with --connect (client of a router): how long to wait for the router at start before "
        "exiting with 2 (s; -1 waits forever; default %(default)s). Once connected, a restarted "
        "router is reconnected to without limit",
    )
    p.add_argument(
        "--history-s",
        type=_non_negative_float,
        default=DEFAULT_HISTORY_S,
        metavar="S",
        help="seconds of strain samples kept for late joiners and for subscribers that missed some "
        "(zenoh-ext advanced publisher cache, at the source's frame rate; 0: none; "
        "default %(default)s)",
    )
    p.add_argument("--realtime", action="store_true", help="pace file sources at their frame rate")
    p.add_argument(
        "--fps", type=_positive_float, default=None, help="frame rate of image globs / videos without one (frames/s)"
    )
    from service.cli import _suffix  # the same rule as measure --out

    p.add_argument(
        "--record",
        metavar="FILE.jsonl",
        type=_suffix(".jsonl", ".json", ".ndjson", streams=True),
        help="also write every record here (flushed per frame; opened, and an existing file replaced, "
        "only once the Zenoh session is up)",
    )
    p.add_argument(
        "--tare-frames", type=_positive_int, default=None, help="number of ok frames averaged for the reference length"
    )
    p.add_argument(
        "--reference-length-mm",
        type=_positive_float,
        default=None,
        help="a known unstrained length between the outermost markers (mm) instead of a tare",
    )
    add_max_strain_sigma_argument(p)  # as measure's
    p.add_argument(
        "--auto-retare",
        action="store_true",
        help="re-take the tare reference automatically when marker identities are re-assigned after a "
        "loss (default: samples are 'lost' until a tare request on <prefix>/control/tare)",
    )
    p.add_argument(
        "--stall-timeout-s",
        type=_positive_float,
        default=DEFAULT_STALL_TIMEOUT_S,
        help="seconds without a frame before the status 'source_stalled' (s)",
    )
    p.add_argument(
        "--wait-subscriber",
        action="store_true",
        help="hold the first frame until a subscriber matches <prefix>/strain (so that it gets every sample)",
    )
    p.add_argument(
        "--wait-timeout-s",
        type=_positive_float,
        default=DEFAULT_WAIT_TIMEOUT_S,
        help="with --wait-subscriber: start anyway after this many seconds (default %(default)s s)",
    )
    p.add_argument(
        "--measure-in-process",
        action="store_true",
        help="decode and measure in the serve process itself (default: in a worker process of its own "
        "session, so that the samples' hand-off to Zenoh does not wait for the CPU the measurement "
        "used; see docs/zenoh.md). --preview-hz implies it (the previews need the images)",
    )
    p.add_argument(
        "--decoder-priority",
        choices=DECODER_PRIORITIES,
        default=None,
        help="CPU priority of the thread that decodes the frames (Linux): idle (SCHED_IDLE: Zenoh's I/O "
        "threads and the subscribers' preempt it at once, but under CPU load it delivered 20-25 "
        "instead of 30 frames/s in one of two runs, see docs/zenoh.md), nice (+5) or normal; "
        "default: normal in the worker process, nice with --measure-in-process",
    )
    p.add_argument(
        "--compute-priority",
        choices=COMPUTE_PRIORITIES,
        default=None,
        help="CPU priority of every thread of the measurement worker (decoder, measurement, library "
        f"thread pools; Linux): normal, nice (+{COMPUTE_NICE}), batch (SCHED_BATCH) or idle "
        f"(SCHED_IDLE); default {DEFAULT_COMPUTE_PRIORITY} (see docs/zenoh.md)",
    )
    p.add_argument(
        "--compute-cpus",
        metavar="LIST",
        default=None,
        help="CPUs the measurement worker's threads may run on: a list such as 1, 1-3 or 0,2-3, 'auto' "
        "(with 2 or more CPUs all but the lowest-numbered one) or 'all'; default "
        f"{DEFAULT_COMPUTE_CPUS} (see docs/zenoh.md)",
    )
    p.add_argument(
        "--service-cpus",
        metavar="LIST",
        default=None,
        help="CPUs the serve process's own threads (the frame loop that puts the samples, Zenoh's I/O "
        "threads) may run on: a list, 'auto' (the CPUs the worker does not use; all when it uses "
        f"them all) or 'all'; default {DEFAULT_SERVICE_CPUS} (see docs/zenoh.md)",
    )
    p.add_argument(
        "--latency-trace",
        metavar="FILE.json",
        help="diagnostics: write the wall-clock times (ns) of each sample's hand-offs (worker sent, pipe "
        "read, frame loop, stamp, put returned) here at the end (kept in memory until then, ~0.5 kB "
        "per frame: for bench runs; bench/bench_latency.py reads it)",
    )
    add_live_output_arguments(p)


# ------------------------------------------------------------------------------------- live outputs
def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a TCP port number, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port 0-65535, got {text!r}")
    return port


def _mcap_file(text: str) -> str:
    if not text.lower().endswith(".mcap"):
        raise argparse.ArgumentTypeError(f"expected a file name ending in .mcap, got {text!r}")
    return text


def add_live_output_arguments(p: argparse.ArgumentParser) -> None:
    """``--preview-hz``, ``--mcap``, ``--foxglove-port``, ``--foxglove-host`` of ``serve``."""
    g = p.add_argument_group("preview, recording and Foxglove")
    g.add_argument(
        "--preview-hz",
        type=_positive_float,
        default=None,
        metavar="R",
        help="publish a reduced JPEG of the left view with the line and numbered markers on "
        "<prefix>/preview at most R times a second (previews/s; default off; e.g. 5); encoded on "
        "its own thread, skipped when busy: it never slows the frame loop",
    )
    g.add_argument(
        "--mcap",
        type=_mcap_file,
        default=None,
        metavar="FILE.mcap",
        help="record every sample, the status events and the previews (with their markers as "
        "annotations) in an MCAP file that Foxglove and PlotJuggler open",
    )
    g.add_argument(
        "--foxglove-port",
        type=_port,
        default=None,
        metavar="P",
        help="serve the same channels live to Foxglove (WebSocket, ws://HOST:P; 0 picks a port)",
    )
    g.add_argument(
        "--foxglove-host",
        default="127.0.0.1",
        metavar="HOST",
        help="address of the Foxglove server (default 127.0.0.1, loopback only; exposing it is explicit)",
    )
