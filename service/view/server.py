"""The view's HTTP server: the page, its assets, a server-sent event stream and two small JSON endpoints.

Routes: ``GET /`` (the page), ``GET /static/<file>`` (its script and style, from the package),
``GET /events`` (``text/event-stream``: a ``hello`` snapshot, then ``sample``, ``status``, ``alive``,
``calibration``, ``preview``, ``feed`` events), ``GET /api/state`` (the snapshot as JSON),
``GET /api/preview/<rig>.jpg`` (the latest preview), ``POST /api/tare/<rig>`` (the Zero button: the
rig's ``control/tare`` query; needs the header ``X-Suture-Strain: tare``, which a page of another
origin cannot send without a CORS permission this server never gives).

The standard library's threading HTTP server, one thread per connection: a view has a handful of pages
open, each holding one event stream; nothing here is fetched from the internet.
"""

from __future__ import annotations

import errno
import json
import logging
import queue
import re
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any
from urllib.parse import unquote, urlsplit

from mono_core.errors import InputError
from service.view.feed import TareError, ZenohFeed
from service.view.hub import Hub

log = logging.getLogger(__name__)

_STATIC = {"index.html": "text/html; charset=utf-8", "view.js": "text/javascript; charset=utf-8",
           "view.css": "text/css; charset=utf-8"}
_RIG = r"([A-Za-z0-9_.\-]+)"
_PREVIEW_RE = re.compile(rf"^/api/preview/{_RIG}\.jpg$")
_TARE_RE = re.compile(rf"^/api/tare/{_RIG}$")
#: Seconds between keep-alive comments on an idle event stream (they also reveal a closed page).
KEEPALIVE_S = 1.0


def _asset(name: str) -> bytes:
    return resources.files("service.view").joinpath("static", name).read_bytes()


class ViewHTTPServer(ThreadingHTTPServer):
    """Serves one :class:`Hub` (and tares through one :class:`ZenohFeed`)."""

    daemon_threads = True

    def __init__(self, address: tuple[str, int], hub: Hub, feed: ZenohFeed | None) -> None:
        self.hub, self.feed = hub, feed
        self.stopping = threading.Event()
        try:
            super().__init__(address, _Handler)
        except OSError as exc:
            host, port = address
            if exc.errno == errno.EADDRINUSE:
                raise InputError(f"--http {host}:{port}: the port is already in use (another view or program "
                                 f"listens there); choose another with --http {host}:PORT") from None
            raise InputError(f"--http {host}:{port}: cannot listen there ({exc.strerror or exc})") from None
        host, port = self.server_address[:2]
        self.url = f"http://{host}:{port}/"
        loopback = host in ("127.0.0.1", "::1", "localhost") or str(host).startswith("127.")
        # DNS rebinding: on loopback, answer only requests addressed to this machine by name or address
        self.allowed_hosts = {f"{h}:{port}" for h in ("127.0.0.1", "localhost", "[::1]", host)} if loopback else None

    def stop(self) -> None:
        self.stopping.set()
        self.hub.close()
        self.shutdown()
        self.server_close()


class _Handler(BaseHTTPRequestHandler):
    server: ViewHTTPServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        log.debug("%s %s", self.address_string(), format % args)

    # ------------------------------------------------------------------ helpers
    def _send(self, status: int, body: bytes, ctype: str, *, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=60" if cache else "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj: Any) -> None:
        self._send(status, json.dumps(obj, separators=(",", ":"), default=str).encode("utf-8"),
                   "application/json")

    def _host_ok(self) -> bool:
        allowed = self.server.allowed_hosts
        if allowed is None or self.headers.get("Host") in allowed:
            return True
        self._json(HTTPStatus.MISDIRECTED_REQUEST, {"error": f"unexpected Host {self.headers.get('Host')!r}"})
        return False

    # ------------------------------------------------------------------ GET
    def do_GET(self) -> None:  # noqa: N802 - the base class's name
        if not self._host_ok():
            return
        path = unquote(urlsplit(self.path).path)
        if path in ("/", "/index.html"):
            self._send(HTTPStatus.OK, _asset("index.html"), _STATIC["index.html"])
        elif path.startswith("/static/") and path[8:] in _STATIC:
            self._send(HTTPStatus.OK, _asset(path[8:]), _STATIC[path[8:]])
        elif path == "/favicon.ico":
            self.send_response(HTTPStatus.NO_CONTENT)
            self.send_header("Content-Length", "0")
            self.end_headers()
        elif path == "/events":
            self._events()
        elif path == "/api/state":
            self._json(HTTPStatus.OK, self.server.hub.snapshot())
        elif m := _PREVIEW_RE.match(path):
            jpeg, _ = self.server.hub.preview(m.group(1))
            if jpeg is None:
                self._json(HTTPStatus.NOT_FOUND, {"error": f"no preview of rig {m.group(1)!r} (serve --preview-hz)"})
            else:
                self._send(HTTPStatus.OK, jpeg, "image/jpeg")
        else:
            self._json(HTTPStatus.NOT_FOUND, {"error": f"no such page: {path}"})

    do_HEAD = do_GET

    def _events(self) -> None:
        hub = self.server.hub
        client, hello = hub.connect()
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream; charset=utf-8")
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Accel-Buffering", "no")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        try:
            self.wfile.write(b"retry: 1000\n\n" + hello)
            while not self.server.stopping.is_set():
                try:
                    chunk = client.queue.get(timeout=KEEPALIVE_S)
                except queue.Empty:
                    chunk = b": keep-alive\n\n"
                if chunk is None:
                    break
                chunks = [chunk]
                while len(chunks) < 64:  # whatever else is ready, in one write
                    try:
                        more = client.queue.get_nowait()
                    except queue.Empty:
                        break
                    if more is None:
                        client.overrun = True
                        break
                    chunks.append(more)
                self.wfile.write(b"".join(chunks))
                if client.overrun:
                    break
        except (BrokenPipeError, ConnectionResetError, TimeoutError):
            pass
        finally:
            hub.disconnect(client)
            if client.overrun and not self.server.stopping.is_set():
                log.warning("a page did not keep up with the samples: disconnected it (it reconnects)")

    # ------------------------------------------------------------------ POST
    def do_POST(self) -> None:  # noqa: N802
        if not self._host_ok():
            return
        length = int(self.headers.get("Content-Length") or 0)
        if length:
            self.rfile.read(min(length, 65536))
        path = unquote(urlsplit(self.path).path)
        m = _TARE_RE.match(path)
        if m is None:
            self._json(HTTPStatus.NOT_FOUND, {"error": f"no such action: {path}"})
            return
        if self.headers.get("X-Suture-Strain") != "tare":
            self._json(HTTPStatus.FORBIDDEN, {"error": "a tare needs the header X-Suture-Strain: tare"})
            return
        rig = m.group(1)
        feed = self.server.feed
        if feed is None:
            self._json(HTTPStatus.SERVICE_UNAVAILABLE, {"ok": False, "error": "not connected to Zenoh"})
            return
        try:
            reply = feed.tare(rig)
        except TareError as exc:
            log.warning("tare of %s failed: %s", rig, exc)
            self._json(HTTPStatus.BAD_GATEWAY, {"ok": False, "rig_id": rig, "error": str(exc)})
            return
        log.info("tare of %s: %s", rig, reply)
        self._json(HTTPStatus.OK, {"ok": True, "rig_id": rig, "reply": reply})
