"""MCAP recordings (``measure --mcap``, ``serve --mcap``) read back with the ``mcap`` reader, and ``--foxglove-port``.

Every record present and in order (compared with the JSONL written by the same run), the schemas declared
(JSON schema, the names Foxglove knows), the status events, and the preview images decodable with their
marker annotations at the same timestamp. The Foxglove server is checked with a minimal WebSocket client:
it advertises the same channels.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time
from pathlib import Path

import cv2
import numpy as np
from mcap.reader import make_reader

from service.mcap_out import STRAIN_JSON_SCHEMA
from service.schema import SCHEMA, StrainRecord


def read_mcap(path: Path) -> tuple[dict, dict[str, list]]:
    """(schemas by topic, [(log_time, sequence, message dict), ...] by topic), in file order."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, "the file has no summary (not closed)"
        schemas = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        encodings = {ch.topic: ch.message_encoding for ch in summary.channels.values()}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message.log_time, message.sequence, json.loads(message.data)))
    assert set(encodings.values()) == {"json"}
    return schemas, out


def test_the_strain_schema_names_every_record_field():
    import dataclasses

    fields = {f.name for f in dataclasses.fields(StrainRecord)}
    assert fields <= set(STRAIN_JSON_SCHEMA["properties"]), fields - set(STRAIN_JSON_SCHEMA["properties"])


def test_measure_mcap_holds_every_record_in_order_with_its_status_events(scene, kit, tmp_path):
    out, mc = tmp_path / "m.jsonl", tmp_path / "m.mcap"
    # the half-size scene's oblique frames are less precise than the 0.05 % bound of an ok frame: lifted here, so
    # that the only loss of tracking is the blank frames this test looks for
    with kit.cli(tmp_path, "measure", "measure", *kit.source_args(scene), "--out", str(out), "--mcap", str(mc),
                 "--max-frames", "180", "--max-strain-sigma", "1") as p:
        assert p.wait(240) == 0, p.log()
    records = kit.read_jsonl(out)
    schemas, msgs = read_mcap(mc)
    strain = msgs["/suture_strain/measure/strain"]
    assert [m for _, _, m in strain] == records and len(records) == 180  # every record, as written, in order
    assert [s for _, s, _ in strain] == list(range(180))
    times = [t for t, _, _ in strain]
    assert times == sorted(times)
    assert abs((times[-1] - times[0]) / 1e9 - (records[-1]["t_s"] - records[0]["t_s"])) < 1e-6  # the recording's clock
    sch = schemas["/suture_strain/measure/strain"]
    assert sch.name == SCHEMA and sch.encoding == "jsonschema"
    assert json.loads(sch.data)["title"] == SCHEMA
    events = [m["event"] for _, _, m in msgs["/suture_strain/measure/status"]]
    assert events[0] == "started" and events[-1] == "source_ended"
    assert "tracking_acquired" in events and "tare_done" in events
    assert "tracking_lost" in events  # the blank frames 150-155
    lost_at = next(m["frame"] for _, _, m in msgs["/suture_strain/measure/status"] if m["event"] == "tracking_lost")
    assert lost_at == min(kit.BLANK_FRAMES) and records[lost_at]["status"] == "lost"


def test_serve_mcap_holds_every_sample_the_published_status_and_decodable_previews(scene, kit, tmp_path):
    rec, mc, ep = tmp_path / "rec.jsonl", tmp_path / "s.mcap", kit.loopback()
    with kit.cli(tmp_path, "serve", "serve", *kit.source_args(scene, fps=60), "--realtime", "--rig-id", "or1",
                 "--listen", ep, "--record", str(rec), "--mcap", str(mc), "--preview-hz", "10") as p:
        assert p.wait(120) == 0, p.log()
    records = kit.read_jsonl(rec)
    schemas, msgs = read_mcap(mc)
    strain = [m for _, _, m in msgs["/suture_strain/or1/strain"]]
    assert len(records) == kit.N_FRAMES and strain == records  # with seq and t_capture_ns, in order
    assert [m["seq"] for m in strain] == list(range(kit.N_FRAMES))
    status = [m for _, _, m in msgs["/suture_strain/or1/status"]]
    assert [m["status_seq"] for m in status] == list(range(len(status)))  # every event published, in order
    assert status[0]["event"] == "started" and status[-1]["event"] == "stopped"
    assert {"tracking_acquired", "tare_done", "tracking_lost", "source_ended"} <= {m["event"] for m in status}
    # previews: ~10/s over 4 s, each a JPEG with its markers as annotations at the same timestamp
    images = msgs["/suture_strain/or1/preview"]
    notes = msgs["/suture_strain/or1/preview/annotations"]
    assert schemas["/suture_strain/or1/preview"].name == "foxglove.CompressedImage"
    assert schemas["/suture_strain/or1/preview/annotations"].name == "foxglove.ImageAnnotations"
    # at most one preview per 0.1 s of the run's wall-clock span (a loaded machine stretches a realtime run)
    span_s = (records[-1]["t_capture_ns"] - records[0]["t_capture_ns"]) / 1e9
    assert 20 <= len(images) == len(notes) <= 10.0 * span_s + 2, (len(images), span_s)
    by_capture = {r["t_capture_ns"]: r for r in records}
    n_markers = 0
    for (t_img, _, img), (t_note, _, note) in zip(images, notes, strict=True):
        assert t_img == t_note
        assert all(c["timestamp"] == img["timestamp"] for c in note["circles"] + note["texts"] + note["points"])
        assert img["format"] == "jpeg" and img["frame_id"] == "or1/left"
        pic = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8), cv2.IMREAD_COLOR)
        assert pic is not None and pic.shape == (512, 640, 3)
        r = by_capture[t_img]  # the record of the frame the preview shows
        markers = r["markers_px_left"] or []
        assert len(note["circles"]) == len(markers) == len(note["texts"])
        for c, (x, y) in zip(note["circles"], markers, strict=True):  # 640 px wide: scale 1
            assert abs(c["position"]["x"] - x) < 0.01 and abs(c["position"]["y"] - y) < 0.01
        n_markers += len(markers)
    assert n_markers > 0


# ------------------------------------------------------------------------------------------- Foxglove
def _ws_messages(port: int, n: int, timeout_s: float = 10.0) -> list[dict]:
    """The first ``n`` JSON text messages a Foxglove WebSocket server sends (a minimal RFC 6455 client)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
    try:
        key = base64.b64encode(os.urandom(16)).decode()
        s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                   f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                   "Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n").encode())
        buf = b""
        while b"\r\n\r\n" not in buf:
            buf += s.recv(4096)
        head, buf = buf.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 101"), head

        def take(k: int) -> bytes:
            nonlocal buf
            while len(buf) < k:
                chunk = s.recv(65536)
                assert chunk, "connection closed"
                buf += chunk
            out, buf = buf[:k], buf[k:]
            return out

        msgs = []
        while len(msgs) < n:
            b0, b1 = take(2)
            length = b1 & 0x7F
            if length == 126:
                length = struct.unpack(">H", take(2))[0]
            elif length == 127:
                length = struct.unpack(">Q", take(8))[0]
            payload = take(length)
            if b0 & 0x0F == 1:  # text
                msgs.append(json.loads(payload))
        return msgs
    finally:
        s.close()


def test_foxglove_port_serves_the_channels_live_and_a_taken_port_is_a_clear_error(scene, kit, tmp_path):
    port, ep = kit.free_port(), kit.loopback()
    with kit.cli(tmp_path, "serve", "serve", *kit.source_args(scene, fps=30), "--realtime", "--rig-id", "fx",
                 "--listen", ep, "--foxglove-port", str(port)) as p:
        assert kit.wait_until(lambda: "Foxglove: open" in p.log() and "kernels ready" in p.log(), 90), p.log()
        time.sleep(1.0)  # samples flowing: the channels exist
        msgs = _ws_messages(port, 2)
        assert msgs[0]["op"] == "serverInfo"
        adv = msgs[1]
        assert adv["op"] == "advertise"
        channels = {c["topic"]: c for c in adv["channels"]}
        assert channels["/suture_strain/fx/strain"]["schemaName"] == SCHEMA
        assert channels["/suture_strain/fx/strain"]["encoding"] == "json"
        assert "/suture_strain/fx/status" in channels
        # a second service asking for the same port: exit 2 with a message, before measuring anything
        with kit.cli(tmp_path, "serve2", "serve", *kit.source_args(scene), "--rig-id", "fy", "--listen",
                     kit.loopback(), "--foxglove-port", str(port)) as p2:
            assert p2.wait(60) == 2, p2.log()
            assert f"--foxglove-port {port}: cannot start the Foxglove server" in p2.log()
            assert "Traceback" not in p2.log()
