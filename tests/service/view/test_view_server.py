"""``suture-strain view`` without a browser: its event stream, tare endpoint and bad input, against real Zenoh.

A peer session on a free loopback port plays the service: it puts samples with chosen ``seq`` numbers (to make
gaps and a restart), declares a liveliness token, answers ``calibration`` and ``control/tare``. The view runs
in-process (``start_view``) or as the command line (``suture-strain view``, for exit codes and messages).
"""

from __future__ import annotations

import http.client
import json
import logging
import socket
import threading
import time

import pytest
import zenoh

from service.publisher import encode_json
from service.view import feed as feed_module
from service.view import start_view
from service.zenoh_config import build_config

RIG = "r1"


def record(seq: int, *, status: str = "ok", strain: float | None = 0.004) -> dict:
    return {"schema": "suture_strain/v1", "frame": seq, "t_s": seq / 30, "status": status,
            "reason": "" if status == "ok" else "markers not found", "strain": strain if status == "ok" else None,
            "strain_sigma": 0.0001 if status == "ok" else None, "seq": seq, "t_capture_ns": time.time_ns(),
            "t_publish_ns": time.time_ns()}


class FakeService:
    """A peer listening on ``ep`` that publishes like ``serve`` (by hand, to choose the seq numbers)."""

    def __init__(self, ep: str, rig: str = RIG) -> None:
        self.session = zenoh.open(build_config(listen=[ep]))
        p = f"suture_strain/{rig}/v1"
        self.strain = self.session.declare_publisher(f"{p}/strain")
        self.status = self.session.declare_publisher(f"{p}/status")
        self.preview = self.session.declare_publisher(f"{p}/preview")
        self.tares = 0

        def on_tare(q: zenoh.Query) -> None:
            self.tares += 1
            q.reply(f"{p}/control/tare", encode_json({"reference_length_mm": 40.0, "state": "done"}))
            q.drop()

        def on_cal(q: zenoh.Query) -> None:
            q.reply(f"{p}/calibration", encode_json({"rig_id": rig, "baseline_mm": 5.5, "imagersize": [640, 512]}))
            q.drop()

        self.q_tare = self.session.declare_queryable(f"{p}/control/tare", on_tare)
        self.q_cal = self.session.declare_queryable(f"{p}/calibration", on_cal)
        self.token = self.session.liveliness().declare_token(f"{p}/alive")

    def close(self) -> None:
        self.session.close()


class Events:
    """Reads the view's server-sent events in a thread."""

    def __init__(self, url_port: int) -> None:
        self.events: list[tuple[str, dict]] = []
        self.conn = http.client.HTTPConnection("127.0.0.1", url_port, timeout=10)
        self.conn.request("GET", "/events")
        self.resp = self.conn.getresponse()
        assert self.resp.status == 200 and self.resp.getheader("Content-Type").startswith("text/event-stream")
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        kind = None
        try:
            for raw in self.resp:
                line = raw.decode().rstrip("\n")
                if line.startswith("event: "):
                    kind = line[7:]
                elif line.startswith("data: ") and kind:
                    self.events.append((kind, json.loads(line[6:])))
                    kind = None
        except (OSError, ValueError):
            pass

    def of(self, kind: str) -> list[dict]:
        return [d for k, d in list(self.events) if k == kind]

    def close(self) -> None:
        self.conn.close()


def http_json(port: int, method: str, path: str, headers: dict | None = None) -> tuple[int, dict]:
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    c.request(method, path, headers=headers or {})
    r = c.getresponse()
    body = r.read()
    c.close()
    return r.status, json.loads(body) if body else {}


@pytest.fixture
def service_and_view(kit):
    ep = kit.loopback()
    svc = FakeService(ep)
    port = kit.free_port()
    view = start_view(rig_id="*", http=("127.0.0.1", port), connect=[ep])
    try:
        assert kit.wait_until(lambda: view.hub.feed["state"] == "connected", 15), view.hub.feed
        yield svc, view, port
    finally:
        view.stop()
        svc.close()


def test_samples_reach_the_page_stream_in_order_with_gaps_counted_and_a_restart_noticed(service_and_view, kit):
    svc, view, port = service_and_view
    ev = Events(port)
    try:
        assert kit.wait_until(lambda: ev.of("hello"), 5)
        assert kit.wait_until(lambda: RIG in view.hub.rigs(), 5)  # the liveliness token (history) is seen
        sent = [0, 1, 2, 5, 6, 7]  # 3 and 4 never sent: two missing
        for seq in sent:
            svc.strain.put(encode_json(record(seq)))
            time.sleep(0.01)
        assert kit.wait_until(lambda: len(ev.of("sample")) >= len(sent), 5), ev.of("sample")
        samples = ev.of("sample")
        assert [s["sample"]["seq"] for s in samples] == sent
        assert [s["gap"] for s in samples] == [0, 0, 0, 2, 0, 0]
        assert samples[-1]["missing"] == 2 and not any(s["reset"] for s in samples)
        assert samples[-1]["sample"]["strain"] == 0.004 and samples[-1]["sample"]["rig_id"] == RIG
        # the service restarts: seq from 0 again -> a reset, the count starts over
        svc.strain.put(encode_json(record(0)))
        assert kit.wait_until(lambda: len(ev.of("sample")) == len(sent) + 1, 5)
        last = ev.of("sample")[-1]
        assert last["reset"] and last["missing"] == 0
        # status events, alive and calibration are forwarded too
        svc.status.put(encode_json({"event": "tare_done", "frame": 0, "reference_length_mm": 40.0, "t_ns": 1}))
        assert kit.wait_until(lambda: ev.of("status"), 5)
        st = ev.of("status")[-1]
        assert st["event"]["event"] == "tare_done" and st["tare"] == {"t_s": 0.0, "frame": 0,
                                                                      "reference_length_mm": 40.0}
        assert kit.wait_until(lambda: view.hub.snapshot()["rigs"][RIG]["calibration"] is not None, 5)
        assert view.hub.snapshot()["rigs"][RIG]["calibration"]["baseline_mm"] == 5.5
        # a page that opens now gets the history in its first event
        ev2 = Events(port)
        try:
            assert kit.wait_until(lambda: ev2.of("hello"), 5)
            snap = ev2.of("hello")[0]["rigs"][RIG]
            assert snap["alive"] is True and snap["last"]["seq"] == 0 and len(snap["history"]) == 1
            assert snap["tares"][0]["reference_length_mm"] == 40.0
        finally:
            ev2.close()
        # the service goes away: its liveliness token goes
        svc.token.undeclare()
        assert kit.wait_until(lambda: any(a["alive"] is False for a in ev.of("alive")), 5), ev.of("alive")
    finally:
        ev.close()


def test_the_zero_endpoint_tares_the_rig_and_refuses_requests_of_other_origins(service_and_view, kit):
    svc, view, port = service_and_view
    code, body = http_json(port, "POST", f"/api/tare/{RIG}")  # no header: what a foreign page could send
    assert code == 403 and "X-Suture-Strain" in body["error"] and svc.tares == 0
    code, body = http_json(port, "POST", f"/api/tare/{RIG}", {"X-Suture-Strain": "tare"})
    assert code == 200 and body["ok"] and body["reply"]["reference_length_mm"] == 40.0 and svc.tares == 1
    t0 = time.monotonic()
    code, body = http_json(port, "POST", "/api/tare/nobody", {"X-Suture-Strain": "tare"})
    assert code == 502 and not body["ok"] and "did not answer" in body["error"]
    assert time.monotonic() - t0 < feed_module.TARE_TIMEOUT_S + 2
    code, body = http_json(port, "GET", "/api/state", {"Host": "evil.example:80"})  # DNS rebinding
    assert code == 421


def test_a_preview_that_is_not_a_jpeg_is_reported_and_a_good_one_is_served(service_and_view, kit):
    import cv2
    import numpy as np

    svc, view, port = service_and_view
    svc.preview.put(b"not an image", attachment=b'{"frame": 3}')
    assert kit.wait_until(lambda: (view.hub.snapshot()["rigs"].get(RIG) or {}).get("preview_error"), 5)
    assert "is not a JPEG image" in view.hub.snapshot()["rigs"][RIG]["preview_error"]
    code, _ = http_json(port, "GET", f"/api/preview/{RIG}.jpg")
    assert code == 404
    ok, jpeg = cv2.imencode(".jpg", np.zeros((40, 50, 3), np.uint8))
    svc.preview.put(jpeg.tobytes(), attachment=b'{"frame": 4, "markers_px": []}')
    assert kit.wait_until(lambda: view.hub.snapshot()["rigs"][RIG]["preview_error"] is None, 5)
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    c.request("GET", f"/api/preview/{RIG}.jpg")
    r = c.getresponse()
    assert r.status == 200 and r.getheader("Content-Type") == "image/jpeg"
    assert cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR).shape == (40, 50, 3)
    c.close()


def test_an_unreachable_endpoint_is_shown_and_logged_then_the_view_connects_when_it_comes(kit, caplog, monkeypatch):
    monkeypatch.setattr(feed_module, "RETRY_S", 0.5)
    ep, port = kit.loopback(), kit.free_port()
    with caplog.at_level(logging.WARNING, logger="service.view.feed"):
        view = start_view(rig_id="ghost", http=("127.0.0.1", port), connect=[ep])
        try:
            assert kit.wait_until(lambda: view.hub.feed["state"] == "error", 15), view.hub.feed
            assert f"cannot reach the Zenoh endpoint {ep}" in view.hub.feed["message"]
            assert any("cannot reach the Zenoh endpoint" in r.getMessage() for r in caplog.records)
            code, state = http_json(port, "GET", "/api/state")
            assert code == 200 and state["feed"]["state"] == "error"
            monkeypatch.setattr(feed_module, "ABSENT_WARNING_S", 0.5)
            svc = FakeService(ep, rig="other")  # something comes up there, but never rig 'ghost'
            try:
                assert kit.wait_until(lambda: view.hub.feed["state"] == "connected", 15), view.hub.feed
                assert kit.wait_until(lambda: any("rig 'ghost' seen" in r.getMessage() for r in caplog.records), 5)
                assert view.hub.rigs() == []
            finally:
                svc.close()
        finally:
            view.stop()


def test_a_port_in_use_and_bad_options_are_clear_command_line_errors(kit, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with kit.cli(tmp_path, "view", "view", "--http", f"127.0.0.1:{port}", "--connect", kit.loopback()) as p:
            assert p.wait(30) == 2
            assert f"--http 127.0.0.1:{port}: the port is already in use" in p.log()
            assert "Traceback" not in p.log()
    with kit.cli(tmp_path, "bad", "view", "--http", "nohost") as p:
        assert p.wait(30) == 2 and "expected HOST:PORT" in p.log()
    with kit.cli(tmp_path, "bad2", "view", "--rig-id", "a/b") as p:
        assert p.wait(30) == 2 and "expected a rig name" in p.log()


def test_a_view_opened_late_shows_the_last_samples_from_the_service_history(kit):
    """The strain subscription is zenoh-ext's advanced subscriber with history: a view started after the
    service published 40 samples gets all of them (in order, none missing, no restart seen), not only the
    next live one; a sample published afterwards follows without a gap."""
    from service.publisher import StrainPublisher

    ep = kit.loopback()
    session = zenoh.open(build_config(listen=[ep]))
    pub = StrainPublisher(session, f"suture_strain/{RIG}/v1", rig_id=RIG, history_samples=100)
    view = None
    try:
        for seq in range(40):
            pub.publish({k: v for k, v in record(seq).items() if k not in ("seq", "t_publish_ns")},
                        t_capture_ns=time.time_ns())
        view = start_view(rig_id="*", http=("127.0.0.1", kit.free_port()), connect=[ep])

        def rig() -> dict:
            return view.hub.snapshot()["rigs"].get(RIG) or {}

        assert kit.wait_until(lambda: len(rig().get("history", [])) >= 40, 15), rig()
        pub.publish({k: v for k, v in record(40).items() if k not in ("seq", "t_publish_ns")},
                    t_capture_ns=time.time_ns())
        assert kit.wait_until(lambda: len(rig()["history"]) == 41, 5), rig()["history"]
        time.sleep(feed_module.LATEST_DELAY_S + 0.5)  # the latest query must not add or reset anything
        state = rig()
        seq_i = state["history_fields"].index("seq")
        assert [h[seq_i] for h in state["history"]] == list(range(41))
        assert state["missing"] == 0 and state["runs"] == 0 and state["last"]["seq"] == 40
    finally:
        if view is not None:
            view.stop()
        pub.close()
        session.close()
