"""``suture-strain view``: a local web page of the live strain, fed by Zenoh.

Open ``http://127.0.0.1:8080/`` (``--http``) beside a running ``suture-strain serve``. Per rig: the
current strain in percent, large, with its +-1 sigma, coloured by status, and the status reason; a
scrolling strain-vs-time plot with the +-2 sigma band, the tare moments and (optionally) the visible
single-camera strain; per-segment strains as bars, the angle to the image plane, the reprojection
residual, the samples missing from the ``seq`` sequence; the left-view preview with the tracked line and
numbered markers (``serve --preview-hz``); a Zero button (the rig's ``control/tare``, with a
confirmation, the reply shown); the calibration summary; a *stale* state when no sample arrived for 1 s
or the rig's liveliness token is gone, and recovery when it comes back.

Modules: :mod:`service.view.feed` (Zenoh), :mod:`service.view.hub` (state and fan-out),
:mod:`service.view.server` (HTTP, server-sent events), ``static/`` (the page: plain HTML, CSS and a
script drawing on canvases; no library, nothing from the internet).

Why the standard library's HTTP server and server-sent events rather than aiohttp or starlette +
uvicorn and a WebSocket: the page only *receives* a stream (the one action, Zero, is a POST), which is
what server-sent events are; the browser's ``EventSource`` reconnects by itself; the Zenoh callbacks are
threads, which a threaded server meets without an event-loop bridge; and it adds no dependency.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from typing import Any

from service.zenoh_config import DEFAULT_CONNECT, endpoint

log = logging.getLogger(__name__)

DEFAULT_HTTP = "127.0.0.1:8080"


def http_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6) -> (host, port)."""
    host, sep, port_s = text.rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_s)
    except ValueError:
        port = -1
    if not sep or not host or not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT such as {DEFAULT_HTTP}, got {text!r}")
    return host, port


def _rig_id(text: str) -> str:
    from service.publisher import _RIG_ID_RE  # here: the options' help loads neither numpy nor Zenoh

    if text != "*" and not _RIG_ID_RE.match(text):
        raise argparse.ArgumentTypeError(f"expected a rig name (letters, digits, _ . -) or '*', got {text!r}")
    return text


def add_view_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``suture-strain view``."""
    p.add_argument("--rig-id", type=_rig_id, default="*", metavar="NAME",
                   help="rig to show, or '*' for every rig on one page (default)")
    p.add_argument("--http", type=http_address, default=http_address(DEFAULT_HTTP), metavar="HOST:PORT",
                   help=f"address of the page (default {DEFAULT_HTTP}: this machine only; another address "
                        "exposes the page, and its Zero button, to that network)")
    p.add_argument("--connect", action="append", type=endpoint, default=None, metavar="ENDPOINT",
                   help=f"Zenoh endpoint of serve or a router, repeatable (default {DEFAULT_CONNECT[0]})")
    p.add_argument("--mode", choices=("peer", "client"), default="client", help="Zenoh session mode (default client)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE.json5",
                   help="full Zenoh configuration (e.g. TLS); the options above are applied on top")


def start_view(*, rig_id: str = "*", http: tuple[str, int] = ("127.0.0.1", 8080), connect: list[str] | None = None,
               mode: str = "client", zenoh_config: str | None = None) -> Any:
    """Start the feed and the HTTP server (in threads); returns the server (``.url``, ``.stop()``).

    Raises
    ------
    InputError
        When the HTTP address cannot be used or the Zenoh options are invalid.
    """
    from service.view.feed import ZenohFeed
    from service.view.hub import Hub
    from service.view.server import ViewHTTPServer

    connect = list(connect or DEFAULT_CONNECT)
    hub = Hub(rig_id, info={"connect": connect, "http": f"{http[0]}:{http[1]}"})
    feed = ZenohFeed(hub, rig_id=rig_id, connect=connect, mode=mode, zenoh_config=zenoh_config)
    server = ViewHTTPServer(http, hub, feed)  # before the feed: a taken port fails at once
    feed.start()
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, name="view-http",
                              daemon=True)
    thread.start()
    stop_server = server.stop

    def stop() -> None:
        stop_server()
        feed.close()
        thread.join(timeout=2.0)

    server.stop = stop  # type: ignore[method-assign]
    return server


def run_view(args: argparse.Namespace) -> int:
    """Run ``suture-strain view`` until Ctrl-C / SIGTERM; returns 0."""
    host = args.http[0]
    if not (host in ("localhost", "::1") or host.startswith("127.")):
        log.warning("the page is exposed on %s: anyone who reaches it there can zero the rig", host)
    server = start_view(rig_id=args.rig_id, http=args.http, connect=args.connect, mode=args.mode,
                        zenoh_config=args.zenoh_config)
    done = threading.Event()
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in old:
        signal.signal(s, lambda *_: done.set())
    print(f"suture-strain view: open {server.url} (rig {args.rig_id}, Zenoh "
          f"{', '.join(args.connect or DEFAULT_CONNECT)}); Ctrl-C stops", flush=True)
    try:
        while not done.wait(0.5):
            pass
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        server.stop()
    return 0


__all__ = ["add_view_arguments", "run_view", "start_view"]
