"""Zenoh layer: config defaults, publisher, client, queryables, liveliness, multi-rig, router restart.

Loopback only (free ports chosen here), multicast and gossip scouting off, every session closed.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest
import zenoh

from mono_core.errors import InputError
from service.client import ClientError, StrainClient
from service.publisher import StrainPublisher, encode_json, key_prefix_for
from service.zenoh_config import DEFAULT_LISTEN, _get, build_config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(cond, timeout_s: float = 5.0, period_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(period_s)
    return cond()


def record(i: int) -> dict:
    return {"schema": "suture_strain/v1", "frame": i, "t_s": i / 30.0, "status": "ok", "reason": "",
            "strain": 1e-4 * i, "length_mm": 20.0 + 1e-3 * i}


@pytest.fixture
def endpoint_():
    return f"tcp/127.0.0.1:{free_port()}"


# ----------------------------------------------------------------------------------- config
def test_default_config_is_loopback_only_and_scouting_off():
    conf = build_config(default_listen=DEFAULT_LISTEN)
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(conf, "scouting/multicast/enabled") is False
    assert _get(conf, "scouting/gossip/enabled") is False
    # a client session listens on nothing (Zenoh's own peer default is tcp/[::]:0, all interfaces)
    assert _get(build_config(), "listen/endpoints") == []
    # 16 transmission batches for data (Zenoh's 2 dropped 5-12 of 1000 samples at 2 kHz under CPU load)
    assert _get(conf, "transport/link/tx/queue/size/data") == 16


def test_config_file_then_cli_options_on_top(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", listen: { endpoints: ["tcp/127.0.0.1:9001"] },'
                 ' connect: { endpoints: ["tcp/127.0.0.1:9002"] }, scouting: { multicast: { enabled: true } } }')
    conf = build_config(config_file=f, default_listen=DEFAULT_LISTEN)
    assert _get(conf, "mode") == "client"
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:9001"]  # the file's, not the default
    assert _get(conf, "scouting/multicast/enabled") is True  # explicitly asked for in the file
    f2 = tmp_path / "q.json5"
    f2.write_text('{ transport: { link: { tx: { queue: { size: { data: 4 } } } } } }')
    assert _get(build_config(config_file=f2), "transport/link/tx/queue/size/data") == 4  # the file's choice
    conf = build_config(config_file=f, mode="peer", connect=["tcp/127.0.0.1:9003"], listen=["tcp/127.0.0.1:9004"])
    assert _get(conf, "mode") == "peer"
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:9003"]
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:9004"]


def test_config_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        build_config(config_file=tmp_path / "missing.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(InputError, match="invalid Zenoh configuration"):
        build_config(config_file=bad)
    with pytest.raises(InputError, match="bad Zenoh endpoint"):
        build_config(connect=["127.0.0.1:7447"])
    with pytest.raises(InputError, match="mode"):
        build_config(mode="satellite")


@pytest.mark.parametrize("rig_id", ["", "a/b", "rig*", "r ig", None])
def test_key_prefix_rejects_bad_rig_ids(rig_id):
    with pytest.raises(InputError, match="rig_id"):
        key_prefix_for(rig_id)


def test_key_prefix():
    assert key_prefix_for("rig1") == "suture_strain/rig1/v1"
    assert key_prefix_for("rig1", "lab/or3/") == "lab/or3"
    with pytest.raises(InputError, match="key_prefix"):
        key_prefix_for("rig1", "lab/*")


def test_encode_json_is_strict_utf8():
    import numpy as np

    payload = encode_json({"a": float("nan"), "b": np.float64(0.5), "c": np.arange(2), "d": "µ"})
    assert json.loads(payload.decode("utf-8")) == {"a": None, "b": 0.5, "c": [0, 1], "d": "µ"}


# ----------------------------------------------------------------------------------- publish / subscribe
def test_300_samples_all_arrive_in_order_with_timestamps(endpoint_):
    with zenoh.open(build_config(listen=[endpoint_])) as session:
        pub = StrainPublisher(session, key_prefix_for("rig1"), rig_id="rig1")
        with StrainClient("rig1", [endpoint_]) as client:
            got: list[dict] = []
            status: list[dict] = []
            client.subscribe(got.append)
            client.subscribe(status.append, topic="status")
            assert wait_until(lambda: client.alive_rigs() == ["rig1"])
            pub.status("started")
            for i in range(300):
                pub.publish(record(i), t_capture_ns=time.time_ns())
                time.sleep(0.0005)
            assert pub.flush(5.0)
            assert wait_until(lambda: len(got) >= 300)
            stats = pub.close()
        assert stats.dropped == 0 and stats.published == 300
    assert [g["seq"] for g in got] == list(range(300))
    assert [g["frame"] for g in got] == list(range(300))
    assert all(g["rig_id"] == "rig1" and g["schema"] == "suture_strain/v1" for g in got)
    assert all(g["t_capture_ns"] <= g["t_publish_ns"] <= g["t_receive_ns"] for g in got)
    assert got[123]["strain"] == pytest.approx(0.0123, abs=1e-12)
    assert [s["event"] for s in status] == ["started"]


def test_publish_stamps_and_puts_on_the_calling_thread(endpoint_):
    """No hand-off to a publishing thread (which waited for the GIL, i.e. for the frame loop): each sample
    is stamped and put before ``publish`` returns, so its ``t_publish_ns`` lies within the call; nothing is
    queued, nothing lost (at ~2 kHz: a burst faster than this in-process subscriber drains its callbacks would
    be dropped by congestion control DROP, which an advanced subscriber recovers)."""
    n = 1000
    calls = []
    with zenoh.open(build_config(listen=[endpoint_])) as session:
        pub = StrainPublisher(session, key_prefix_for("rig1"), rig_id="rig1")
        with StrainClient("rig1", [endpoint_], history=False) as client:
            got: list[dict] = []
            client.subscribe(got.append)
            assert wait_until(pub.has_subscriber)
            for i in range(n):
                t0 = time.time_ns()
                seq = pub.publish(record(i), t_capture_ns=t0)
                calls.append((seq, t0, time.time_ns()))
                time.sleep(0.0005)
            assert pub.stats.pending == 0  # nothing left to hand over
            assert wait_until(lambda: len(got) >= n, 10.0), \
                (len(got), sorted(set(range(n)) - {g["seq"] for g in got})[:20])
            stats = pub.close()
    assert stats.dropped == 0 and stats.published == stats.submitted == n
    assert [g["seq"] for g in got] == list(range(n))
    assert all(t0 <= g["t_publish_ns"] <= t1 for g, (_, t0, t1) in zip(got, calls, strict=True))
    per_call_ms = sorted((t1 - t0) / 1e6 for _, t0, t1 in calls)
    assert per_call_ms[n // 2] < 1.0  # encode + put, no wait (median; the machine is shared)


def test_queryables_latest_calibration_tare(endpoint_):
    calls = []

    def tare():
        calls.append(1)
        return 21.5 if len(calls) == 1 else None

    with zenoh.open(build_config(listen=[endpoint_])) as session:
        pub = StrainPublisher(session, key_prefix_for("rig1"), rig_id="rig1",
                              calibration={"baseline_mm": 5.5, "rms_px": 0.12}, tare_callback=tare)
        with StrainClient("rig1", [endpoint_]) as client:
            assert wait_until(lambda: client.alive_rigs() == ["rig1"])
            assert client.latest() is None  # nothing published yet
            for i in range(5):
                pub.publish(record(i), t_capture_ns=time.time_ns())
            assert pub.flush(5.0)
            latest = client.latest()
            assert latest["seq"] == 4 and latest["frame"] == 4
            assert client.calibration()["baseline_mm"] == 5.5
            first = client.tare()
            assert first["state"] == "done" and first["reference_length_mm"] == 21.5
            second = client.tare()
            assert second["state"] == "collecting" and second["reference_length_mm"] is None
            with pytest.raises(ClientError, match="choose one rig"):
                StrainClient("*", [endpoint_]).tare()
        pub.close()
    assert len(calls) == 2


def test_tare_reply_values_and_errors(endpoint_):
    def broken():
        raise RuntimeError("pipeline busy")

    with zenoh.open(build_config(listen=[endpoint_])) as session:
        ok = StrainPublisher(session, key_prefix_for("good"), rig_id="good", tare_callback=lambda: 21.5)
        bad = StrainPublisher(session, key_prefix_for("bad"), rig_id="bad", tare_callback=broken)
        none = StrainPublisher(session, key_prefix_for("none"), rig_id="none")
        with StrainClient("good", [endpoint_]) as c_ok, StrainClient("bad", [endpoint_]) as c_bad, \
                StrainClient("none", [endpoint_]) as c_none:
            assert wait_until(lambda: c_ok.alive_rigs() == ["good"])
            reply = c_ok.tare()
            assert reply["state"] == "done" and reply["reference_length_mm"] == 21.5
            with pytest.raises(ClientError, match="pipeline busy"):
                c_bad.tare()
            with pytest.raises(ClientError, match="not available"):
                c_none.tare()
            with pytest.raises(ClientError, match="no calibration"):
                c_none.calibration()
        for p in (ok, bad, none):
            p.close()


def test_liveliness_appear_and_disappear(endpoint_):
    events: list[tuple[str, bool]] = []
    with zenoh.open(build_config(listen=[endpoint_])) as session:
        with StrainClient("*", [endpoint_]) as client:
            client.watch_alive(lambda rig, alive: events.append((rig, alive)))
            pub = StrainPublisher(session, key_prefix_for("rigA"), rig_id="rigA")
            assert wait_until(lambda: ("rigA", True) in events)
            # a liveliness get right after the token's appearance may not see it yet (2 of 6 runs did not)
            assert wait_until(lambda: client.alive_rigs() == ["rigA"])
            pub.close()
            assert wait_until(lambda: ("rigA", False) in events)
            assert wait_until(lambda: client.alive_rigs() == [])
    assert events == [("rigA", True), ("rigA", False)]


def test_late_joiner_gets_latest_sample(endpoint_):
    with zenoh.open(build_config(listen=[endpoint_])) as session:
        pub = StrainPublisher(session, key_prefix_for("rig1"), rig_id="rig1")
        for i in range(10):
            pub.publish(record(i), t_capture_ns=time.time_ns())
        assert pub.flush(5.0)
        with StrainClient("rig1", [endpoint_]) as client:  # joins after the samples were sent
            assert wait_until(lambda: client.alive_rigs() == ["rig1"])
            latest = client.latest()
        pub.close()
    assert latest["seq"] == 9


def router_config(ep: str) -> zenoh.Config:
    return build_config(mode="router", listen=[ep])


def test_two_rigs_through_a_router_one_wildcard_subscriber(endpoint_):
    with zenoh.open(router_config(endpoint_)) as _router, \
            zenoh.open(build_config(connect=[endpoint_])) as s1, \
            zenoh.open(build_config(connect=[endpoint_])) as s2:  # clients of the router
        p1 = StrainPublisher(s1, key_prefix_for("rigA"), rig_id="rigA")
        p2 = StrainPublisher(s2, key_prefix_for("rigB"), rig_id="rigB")
        with StrainClient("*", [endpoint_]) as client:
            it = client.samples(timeout_s=2.0)
            assert wait_until(lambda: client.alive_rigs() == ["rigA", "rigB"])
            # and the publishers know the route to it (through the router): a sample put before is dropped
            # at its source, and the history query answered before it had nothing (12 of 20 lost under load)
            assert wait_until(lambda: p1.has_subscriber() and p2.has_subscriber())
            for i in range(20):  # paced (500 Hz): a burst can overrun a queue under load (congestion control DROP)
                p1.publish(record(i), t_capture_ns=time.time_ns())
                p2.publish(record(100 + i), t_capture_ns=time.time_ns())
                time.sleep(0.002)
            got = []
            for s in it:
                got.append(s)
                if len(got) == 40:
                    break
            assert {s["rig_id"] for s in client.latest_all()} == {"rigA", "rigB"}
        p1.close()
        p2.close()
    by_rig = {r: [s["seq"] for s in got if s["rig_id"] == r] for r in ("rigA", "rigB")}
    assert by_rig == {"rigA": list(range(20)), "rigB": list(range(20))}
    assert {s["frame"] for s in got if s["rig_id"] == "rigB"} == set(range(100, 120))


def test_publisher_keeps_going_and_reconnects_after_router_restart(endpoint_):
    got: list[dict] = []
    router = zenoh.open(router_config(endpoint_))
    try:
        with zenoh.open(build_config(connect=[endpoint_])) as s_pub, \
                zenoh.open(build_config(connect=[endpoint_])) as s_sub:
            s_sub.declare_subscriber("suture_strain/*/v1/strain",
                                     lambda s: got.append(json.loads(s.payload.to_bytes())))
            pub = StrainPublisher(s_pub, key_prefix_for("rig1"), rig_id="rig1")
            seq = 0
            assert wait_until(lambda: (pub.publish(record(0), t_capture_ns=time.time_ns()) is not None)
                              and len(got) > 0)
            router.close()
            t0 = time.monotonic()
            for _ in range(20):  # the frame loop is not blocked by the dead router
                seq = pub.publish(record(1), t_capture_ns=time.time_ns())
            assert time.monotonic() - t0 < 0.1
            time.sleep(0.3)
            router = zenoh.open(router_config(endpoint_))
            n_before = len(got)
            t_restart = time.monotonic()

            def arrived_again():
                pub.publish(record(2), t_capture_ns=time.time_ns())
                time.sleep(0.05)
                return any(g["frame"] == 2 for g in got[n_before:])

            assert wait_until(arrived_again, timeout_s=10.0)
            reconnect_s = time.monotonic() - t_restart
            pub.close()
    finally:
        router.close()
    assert seq >= 20
    assert reconnect_s < 5.0  # retry period is 0.2 .. 2 s


# ----------------------------------------------------------------------------------- history and recovery
def _publish_in_thread(pub: StrainPublisher, n: int, period_s: float, published: list[int]) -> threading.Thread:
    def run() -> None:
        for i in range(n):
            published.append(pub.publish(record(i), t_capture_ns=time.time_ns()))
            time.sleep(period_s)

    th = threading.Thread(target=run)
    th.start()
    return th


def test_a_late_joiner_gets_every_seq_exactly_once(endpoint_):
    """A subscriber joining after 60 of 150 samples (a subscriber that started 6 s after ``serve`` used to get
    294 of 400): the advanced subscriber first gets the history, then the live samples, each once, in order;
    a plain subscriber joining at the same time keeps working (the live samples only)."""
    n, published, plain = 150, [], []
    with zenoh.open(build_config(listen=[endpoint_])) as session:
        pub = StrainPublisher(session, key_prefix_for("rig1"), rig_id="rig1", history_samples=300)
        th = _publish_in_thread(pub, n, 0.01, published)
        assert wait_until(lambda: len(published) >= 60, 15.0)
        with StrainClient("rig1", [endpoint_]) as late, StrainClient("rig1", [endpoint_], history=False) as c_plain:
            joined_at = len(published)
            got: list[dict] = []
            late.subscribe(got.append)
            c_plain.subscribe(plain.append)
            th.join(10)
            assert wait_until(lambda: len(got) >= n and len(plain) >= 1, 10.0)
            time.sleep(0.2)  # nothing more (no duplicate) may come
            missed = late.missed
        pub.close()
    assert [g["seq"] for g in got] == list(range(n)) and missed == {}
    seq_plain = [p["seq"] for p in plain]
    assert seq_plain == list(range(seq_plain[0], n)) and seq_plain[0] >= joined_at  # live only, no gap


def test_a_subscriber_whose_router_restarts_mid_stream_gets_every_seq_exactly_once(endpoint_):
    """Publisher and subscriber are clients of a router that goes down for 0.5 s while 100 samples/s are
    published: the advanced subscriber recovers the missed ones from the publisher's cache (each seq once,
    in order); a plain subscriber beside it has a gap."""
    n, published, got, plain = 300, [], [], []
    router = zenoh.open(router_config(endpoint_))
    try:
        with zenoh.open(build_config(connect=[endpoint_])) as s_pub, StrainClient("rig1", [endpoint_]) as client, \
                StrainClient("rig1", [endpoint_], history=False) as c_plain:
            pub = StrainPublisher(s_pub, key_prefix_for("rig1"), rig_id="rig1", history_samples=300)
            client.subscribe(got.append)
            c_plain.subscribe(plain.append)
            assert wait_until(pub.has_subscriber, 15.0)
            th = _publish_in_thread(pub, n, 0.01, published)
            assert wait_until(lambda: len(got) >= 50, 15.0)
            router.close()
            down_at = len(published)
            time.sleep(0.5)
            router = zenoh.open(router_config(endpoint_))
            th.join(20)
            assert wait_until(lambda: len(got) >= n, 15.0), f"{len(got)} of {n} after the restart"
            time.sleep(0.2)
            missed = client.missed
            pub.close()
    finally:
        router.close()
    assert [g["seq"] for g in got] == list(range(n)) and missed == {}
    seq_plain = [p["seq"] for p in plain]
    assert seq_plain == sorted(set(seq_plain)) and len(seq_plain) < n and down_at < n  # plain: a gap


def test_samples_older_than_the_history_are_reported_missed(endpoint_):
    """A cache of 5 samples and a subscriber cut off (router down) while ~50 are published: it recovers the
    last ones the cache still holds and reports the others as missed; received + missed = published."""
    n_before, n_down, n_after = 20, 50, 20
    got, misses = [], []
    router = zenoh.open(router_config(endpoint_))
    try:
        with zenoh.open(build_config(connect=[endpoint_])) as s_pub, \
                StrainClient("rig1", [endpoint_], on_miss=lambda rig, k: misses.append((rig, k))) as client:
            pub = StrainPublisher(s_pub, key_prefix_for("rig1"), rig_id="rig1", history_samples=5)
            client.subscribe(got.append)
            assert wait_until(pub.has_subscriber, 15.0)
            for i in range(n_before):  # paced: a burst can overrun the router's queue (dropped: DROP)
                pub.publish(record(i), t_capture_ns=time.time_ns())
                time.sleep(0.005)
            assert wait_until(lambda: len(got) == n_before, 15.0)
            router.close()
            for i in range(n_down):  # nobody receives these, the cache keeps the last 5
                pub.publish(record(n_before + i), t_capture_ns=time.time_ns())
            router = zenoh.open(router_config(endpoint_))
            assert wait_until(lambda: pub.has_subscriber() and client.alive_rigs() == ["rig1"], 15.0)
            for i in range(n_after):
                pub.publish(record(n_before + n_down + i), t_capture_ns=time.time_ns())
                time.sleep(0.01)
            total = n_before + n_down + n_after
            assert wait_until(lambda: got and got[-1]["seq"] == total - 1, 10.0)
            time.sleep(0.2)
            pub.close()
    finally:
        router.close()
    seqs = [g["seq"] for g in got]
    assert seqs == sorted(set(seqs))  # in order, never twice
    n_missed = sum(k for _, k in misses)
    assert {rig for rig, _ in misses} == {"rig1"} and client.missed == {"rig1": n_missed}
    assert len(seqs) + n_missed == total and n_missed >= n_down - 5
