"""``serve`` and ``listen`` end to end: real subprocesses, real rendered input, the real pipeline.

Input: the synthetic renderer's oblique suture on a small 320x256 stereo rig (its true camera models
as ``--rig``), rendered once per module: a 300-frame side-by-side MJPG video and a 24-frame PNG
sequence. Networking: loopback endpoints on free ports chosen here, multicast and gossip scouting
off (the service's defaults), every session closed, every wait bounded. What is measured (strain
values) does not matter here: the counts, ``seq`` numbers, status events and record files do.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from service.client import StrainClient
from service.compute_sched import available_cpus
from service.publisher import key_prefix_for
from service.schema import SCHEMA, STATUSES, StrainRecord
from service.serve import run_service
from service.synthetic import SyntheticRig, preset, write_scenario
from service.zenoh_config import DEFAULT_LISTEN, _get, build_config

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
RIG_ID = "e2e"
#: Keys of a received sample that its record line does not have (or has as null).
_TRANSPORT_KEYS = ("t_publish_ns", "t_receive_ns", "rig_id", "received")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(cond, timeout_s: float, period_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(period_s)
    return cond()


def read_jsonl(path: Path) -> list[dict]:
    """The complete lines of a JSONL file (a line being written is left out)."""
    if not path.exists():
        return []
    text = path.read_text(encoding="utf-8")
    return [json.loads(x) for x in text.splitlines(keepends=True) if x.endswith("\n")]


def n_lines(path: Path) -> int:
    return path.read_bytes().count(b"\n") if path.exists() else 0


@contextlib.contextmanager
def cli(tmp_path: Path, name: str, *args: str) -> Iterator[subprocess.Popen]:
    """``python -m service.cli <args>`` with stdout/stderr in ``<name>.out``/``.err``; never left running."""
    out = open(tmp_path / f"{name}.out", "w")  # noqa: SIM115 - closed below
    err = open(tmp_path / f"{name}.err", "w")  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", *args], cwd=ROOT, env=ENV, stdout=out, stderr=err)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        out.close()
        err.close()


def log_of(tmp_path: Path, name: str) -> str:
    return (tmp_path / f"{name}.err").read_text()[-3000:]


def finished(proc: subprocess.Popen, timeout_s: float, tmp_path: Path, name: str) -> int:
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{name} did not finish within {timeout_s} s:\n{log_of(tmp_path, name)}")


def same_as_record(sample: dict, rec: dict) -> bool:
    """A received sample is its record line plus the transport fields."""
    a = {k: v for k, v in sample.items() if k not in _TRANSPORT_KEYS}
    b = {k: v for k, v in rec.items() if k not in _TRANSPORT_KEYS}
    return a == b


@pytest.fixture(scope="module")
def rig() -> SyntheticRig:
    return SyntheticRig.endoscope(width_px=320, height_px=256, f_px=275.0)


@pytest.fixture(scope="module")
def clip300(tmp_path_factory, rig) -> dict[str, Path]:
    """300 frames (10 s at 30 frames/s), side-by-side MJPG, and the true rig."""
    return write_scenario(preset("oblique", rig=rig, n_frames=300), tmp_path_factory.mktemp("clip300"),
                          layout="sbs", codec="MJPG")


@pytest.fixture(scope="module")
def clip_png(tmp_path_factory, rig) -> dict[str, Path]:
    """24 frames as left/ and right/ PNG sequences, and the true rig."""
    return write_scenario(preset("oblique", rig=rig, n_frames=24), tmp_path_factory.mktemp("clip_png"), layout="png")


def png_args(paths: dict[str, Path]) -> list[str]:
    return ["--rig", str(paths["rig"]), "--left", str(paths["left"] / "*.png"), "--right",
            str(paths["right"] / "*.png"), "--fps", "30"]


# ------------------------------------------------------------------------------------------ 1
def test_every_sample_of_a_300_frame_file_reaches_a_listener_there_from_the_start(clip300, tmp_path):
    ep, rec = loopback(), tmp_path / "rec.jsonl"
    with cli(tmp_path, "listen", "listen", "--rig-id", RIG_ID, "--format", "json", "--connect", ep,
             "--connect-timeout-s", "30", "--count", "300", "--timeout-s", "30") as listener, \
            cli(tmp_path, "serve", "serve", "--rig", str(clip300["rig"]), "--sbs", str(clip300["video"]),
                "--rig-id", RIG_ID, "--listen", ep, "--record", str(rec), "--wait-subscriber",
                "--wait-timeout-s", "30") as server:
        assert finished(server, 90, tmp_path, "serve") == 0, log_of(tmp_path, "serve")
        assert finished(listener, 30, tmp_path, "listen") == 0, log_of(tmp_path, "listen")
    samples = read_jsonl(tmp_path / "listen.out")
    records = read_jsonl(rec)
    assert [s["seq"] for s in samples] == list(range(300))
    assert [s["frame"] for s in samples] == list(range(300))
    assert [r["seq"] for r in records] == list(range(300))
    assert all(s["received"]["rig_id"] == RIG_ID and s["received"]["key"] == f"suture_strain/{RIG_ID}/v1/strain"
               and s["t_capture_ns"] <= s["t_publish_ns"] <= s["received"]["t_receive_ns"] for s in samples)
    # listen --format json prints records the project's own validator accepts (it used to add unknown fields)
    assert [StrainRecord.from_dict(s).seq for s in samples] == list(range(300))
    assert all(same_as_record(s, r) for s, r in zip(samples, records, strict=True))
    assert "300 frames" in log_of(tmp_path, "serve") and "300 published, 0 dropped" in log_of(tmp_path, "serve")


# ------------------------------------------------------------------------------------------ 2
def test_serve_clients_do_not_listen_by_default():
    """A ``serve --connect`` session is a client of a router: it must not bind the default 7447 too."""
    conf = build_config(connect=["tcp/127.0.0.1:7000"], default_listen=DEFAULT_LISTEN, connect_timeout_s=-1)
    assert _get(conf, "mode") == "client" and _get(conf, "listen/endpoints") == []
    conf = build_config(connect=["tcp/127.0.0.1:7000"], listen=["tcp/127.0.0.1:7001"], default_listen=DEFAULT_LISTEN)
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7001"]  # explicit: kept
    assert _get(build_config(default_listen=DEFAULT_LISTEN), "listen/endpoints") == list(DEFAULT_LISTEN)  # peer


def alive_rigs(session: zenoh.Session) -> set[str]:
    replies = session.liveliness().get("suture_strain/*/v1/alive", timeout=1.0)
    return {str(r.ok.key_expr).split("/")[1] for r in replies if r.ok is not None}


def test_two_serve_processes_through_a_router_one_wildcard_listen(clip_png, tmp_path):
    ep = loopback()
    n = 24
    recs = {r: tmp_path / f"{r}.jsonl" for r in ("rigA", "rigB")}
    with zenoh.open(build_config(mode="router", listen=[ep])) as router, \
            cli(tmp_path, "serveA", "serve", *png_args(clip_png), "--rig-id", "rigA", "--connect", ep,
                "--record", str(recs["rigA"]), "--wait-subscriber", "--wait-timeout-s", "30") as a, \
            cli(tmp_path, "serveB", "serve", *png_args(clip_png), "--rig-id", "rigB", "--connect", ep,
                "--record", str(recs["rigB"]), "--wait-subscriber", "--wait-timeout-s", "30") as b:
        # both services are up at the same time on one machine (waiting for a subscriber) ...
        assert wait_until(lambda: alive_rigs(router) == {"rigA", "rigB"}, 30), \
            log_of(tmp_path, "serveA") + log_of(tmp_path, "serveB")
        # ... then one wildcard listener gets both
        with cli(tmp_path, "listen", "listen", "--rig-id", "*", "--format", "json", "--connect", ep,
                 "--count", str(2 * n), "--timeout-s", "30") as listener:
            assert finished(a, 60, tmp_path, "serveA") == 0, log_of(tmp_path, "serveA")
            assert finished(b, 60, tmp_path, "serveB") == 0, log_of(tmp_path, "serveB")
            assert finished(listener, 30, tmp_path, "listen") == 0, log_of(tmp_path, "listen")
    samples = read_jsonl(tmp_path / "listen.out")
    assert sorted({s["received"]["rig_id"] for s in samples}) == ["rigA", "rigB"]
    for rig_id, path in recs.items():
        mine = [s for s in samples if s["received"]["rig_id"] == rig_id]
        assert [s["seq"] for s in mine] == list(range(n)), rig_id  # per rig: all, in order
        assert all(same_as_record(s, r) for s, r in zip(mine, read_jsonl(path), strict=True))


# ------------------------------------------------------------------------------------------ 3
def test_a_subscriber_that_leaves_and_comes_back_after_a_router_restart(clip300, tmp_path):
    """``serve --connect`` to a router. A plain subscriber leaves, the router goes down and comes back: serve
    keeps measuring and recording all along, reconnects; the returning subscriber (with history, the default)
    gets every sample from seq 0 once, including those measured while nobody listened, then the live ones;
    ``latest`` answers; SIGTERM then stops the real pipeline cleanly (exit 130)."""
    ep, rec = loopback(), tmp_path / "rec.jsonl"
    first, second, status = [], [], []
    router = zenoh.open(build_config(mode="router", listen=[ep]))
    try:
        with cli(tmp_path, "serve", "serve", "--rig", str(clip300["rig"]), "--sbs", str(clip300["video"]),
                 "--rig-id", RIG_ID, "--connect", ep, "--record", str(rec), "--realtime") as server:
            with StrainClient(RIG_ID, [ep], connect_timeout_s=10, history=False) as c:  # plain: live only
                c.subscribe(first.append)
                assert wait_until(lambda: len(first) >= 10, 30), log_of(tmp_path, "serve")
            router.close()  # the subscriber has left, then the router goes down
            left_at = n_lines(rec)
            assert wait_until(lambda: n_lines(rec) >= left_at + 20, 20), "serve stopped measuring without a router"
            router = zenoh.open(build_config(mode="router", listen=[ep]))
            with StrainClient(RIG_ID, [ep], connect_timeout_s=10) as c:
                c.subscribe(status.append, topic="status")
                c.subscribe(second.append)
                assert wait_until(lambda: len(second) >= left_at + 30, 20), \
                    "serve did not reconnect to the restarted router"
                latest = c.latest(timeout_s=5)
                server.send_signal(signal.SIGTERM)
                assert finished(server, 10, tmp_path, "serve") == 130, log_of(tmp_path, "serve")
                assert wait_until(lambda: any(e["event"] == "stopped" for e in status), 5)
    finally:
        router.close()
    records = read_jsonl(rec)
    n = len(records)
    assert n_lines(rec) == n and [r["seq"] for r in records] == list(range(n))  # complete, every line whole
    assert [r["frame"] for r in records] == list(range(n)) and n < 300  # stopped by the signal
    seq1, seq2 = [s["seq"] for s in first], [s["seq"] for s in second]
    assert seq1 == list(range(seq1[0], seq1[0] + len(seq1)))  # no gap while subscribed
    assert seq1[-1] < left_at  # the plain subscriber left before the router went down
    assert seq2 == list(range(len(seq2))) and len(seq2) >= left_at + 30  # history: all, once, in order
    assert all(same_as_record(s, records[s["seq"]]) for s in first + second)
    assert latest is not None and latest["rig_id"] == RIG_ID and left_at + 20 <= latest["seq"] < n
    assert same_as_record(latest, records[latest["seq"]])
    stopped = next(e for e in status if e["event"] == "stopped")
    assert (stopped["frames"], stopped["end"], stopped["published_samples"], stopped["dropped_samples"]) == \
        (n, "stopped", n, 0)


# ------------------------------------------------------------------------------------------ 4
def _threads(pid: int) -> dict[int, tuple[str, frozenset[int]]]:
    """``{tid: (comm, CPUs)}`` of a running process."""
    out = {}
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(t)] = (Path(f"/proc/{pid}/task/{t}/comm").read_text().strip(),
                           frozenset(os.sched_getaffinity(int(t))))
        except (OSError, ProcessLookupError):  # a thread that just ended
            pass
    return out


def assert_cpu_split(pid: int) -> None:
    """``serve``'s default on 2+ CPUs: every thread of its process (the frame loop, Zenoh's ``tx-*``/``rx-*``)
    on the lowest-numbered CPU at its normal priority, every thread of its measurement worker on the others at
    ``SCHED_IDLE``."""
    cpus = sorted(available_cpus())
    own = _threads(pid)
    assert any(comm.startswith(("tx-", "rx-")) for comm, _ in own.values()), own  # Zenoh's I/O threads
    assert {c for _, c in own.values()} == {frozenset(cpus[:1])}, own
    children = [int(d) for d in os.listdir("/proc") if d.isdigit() and _ppid(int(d)) == pid
                and b"spawn_main" in _cmdline(int(d))]  # not multiprocessing's resource tracker
    assert len(children) == 1, children  # the worker
    worker = _threads(children[0])
    assert len(worker) >= 2 and {c for _, c in worker.values()} == {frozenset(cpus[1:])}, worker
    assert {os.sched_getscheduler(t) for t in worker} == {os.SCHED_IDLE}, worker
    assert os.SCHED_IDLE not in {os.sched_getscheduler(t) for t in own}, own


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def _ppid(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


def test_sigint_stops_a_real_serve_cleanly(clip300, tmp_path):
    ep, rec = loopback(), tmp_path / "rec.jsonl"
    status, samples = [], []
    with cli(tmp_path, "serve", "serve", "--rig", str(clip300["rig"]), "--sbs", str(clip300["video"]),
             "--rig-id", RIG_ID, "--listen", ep, "--record", str(rec), "--realtime", "--wait-subscriber",
             "--wait-timeout-s", "30") as server:
        with StrainClient(RIG_ID, [ep], connect_timeout_s=30) as c:
            c.subscribe(status.append, topic="status")
            c.subscribe(samples.append)
            assert wait_until(lambda: n_lines(rec) >= 20, 30), log_of(tmp_path, "serve")
            if len(available_cpus()) >= 2 and hasattr(os, "sched_getaffinity"):  # the default CPU split
                assert_cpu_split(server.pid)
            tare = c.tare(timeout_s=5)  # the real pipeline re-zeros on the frame-loop thread
            t_signal = time.monotonic()
            server.send_signal(signal.SIGINT)
            assert finished(server, 10, tmp_path, "serve") == 130, log_of(tmp_path, "serve")  # as README says
            t_exit = time.monotonic() - t_signal
            assert wait_until(lambda: any(e["event"] == "stopped" for e in status), 5)
    records = read_jsonl(rec)
    n = len(records)
    assert n_lines(rec) == n >= 20 and [r["seq"] for r in records] == list(range(n))
    assert t_exit < 5.0  # no hang at exit (the frame loop stops after the current frame)
    events = [e["event"] for e in status]
    assert events[0] == "started" and events[-1] == "stopped" and "source_ended" not in events
    # the reference is collected again from the next ok frames: not known when the reply is sent
    assert (tare["state"], tare["reference_length_mm"]) == ("collecting", None) and "tare_requested" in events
    stopped = status[-1]
    assert (stopped["frames"], stopped["end"], stopped["published_samples"], stopped["dropped_samples"]) == \
        (n, "stopped", n, 0)
    assert [s["seq"] for s in samples] == list(range(n))  # --wait-subscriber: all of them, up to the stop
    assert f"stopped: {n} frames" in log_of(tmp_path, "serve")


# ------------------------------------------------------------------------------------------ 5
def test_a_corrupt_png_in_the_middle_is_an_error_record_and_a_status_event(clip_png, tmp_path):
    n, bad = 24, 10
    paths = dict(clip_png)
    for view in ("left", "right"):
        paths[view] = tmp_path / view
        shutil.copytree(clip_png[view], paths[view])
    victim = paths["left"] / f"{bad:06d}.png"
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])  # truncated: libpng cannot decode it
    ep, rec = loopback(), tmp_path / "rec.jsonl"
    status, samples = [], []
    with cli(tmp_path, "serve", "serve", *png_args(paths), "--rig-id", RIG_ID, "--listen", ep, "--record", str(rec),
             "--wait-subscriber", "--wait-timeout-s", "30") as server:
        with StrainClient(RIG_ID, [ep], connect_timeout_s=30) as c:
            c.subscribe(status.append, topic="status")
            c.subscribe(samples.append)
            assert finished(server, 30, tmp_path, "serve") == 0, log_of(tmp_path, "serve")
            assert wait_until(lambda: any(e["event"] == "stopped" for e in status), 5)
    records = read_jsonl(rec)
    assert [r["frame"] for r in records] == list(range(n)) and [r["seq"] for r in records] == list(range(n))
    assert records[bad]["status"] == "error" and f"{victim.name}: cannot decode image" in records[bad]["reason"]
    assert records[bad]["strain"] is None and records[bad]["markers_px_left"] is None
    # the other frames went through the measurement (whatever its verdict), none is a decoding error
    assert all("cannot decode" not in r["reason"] for i, r in enumerate(records) if i != bad)
    # (at most 2 measurement failures of the pipeline itself: 2 of 300 frames of the 320x256 clip raised)
    measured = [r for i, r in enumerate(records) if i != bad and r["status"] in STATUSES - {"error"}]
    assert len(measured) >= n - 1 - 2, [r["reason"] for r in records if r["status"] == "error"]
    frame_errors = [e for e in status if e["event"] == "frame_error"]
    assert any(e["frame"] == bad and victim.name in e["reason"] for e in frame_errors)
    events = [e["event"] for e in status]
    assert events[0] == "started" and events[-2:] == ["source_ended", "stopped"]
    assert status[-2]["frames"] == status[-2]["published_samples"] == n  # sent after the source's last sample
    assert status[-1]["frames"] == n and status[-1]["end"] == "source_ended" and status[-1]["frames_error"] >= 1
    assert [s["seq"] for s in samples] == list(range(n)) and samples[bad]["status"] == "error"


# ------------------------------------------------------------------------------------------ event order
class _Frame:
    def __init__(self, i: int) -> None:
        self.index, self.t_s, self.t_capture_ns, self.error = i, i / 30.0, time.time_ns(), None
        self.left = self.right = None


class _InstantPipeline:
    """Answers at once, so that the frame loop runs ahead of the publishing thread."""

    def process(self, frame):
        return StrainRecord(frame=frame.index, t_s=frame.t_s, status="lost", reason="test")

    def tare(self):
        return None


def test_source_ended_comes_after_the_last_sample_of_the_source():
    """In process: the frame loop is far ahead of the publishing thread at the end of the source; the
    ``source_ended`` event still counts every sample (it used to overtake the pending ones)."""
    ep, n = loopback(), 500
    status, done = [], threading.Event()

    def watch() -> None:
        with StrainClient(RIG_ID, [ep], connect_timeout_s=10) as c:
            c.subscribe(status.append, topic="status")
            c.subscribe(lambda _s: None)  # a strain subscriber: the service waits for it
            wait_until(lambda: any(e["event"] == "stopped" for e in status), 20)
        done.set()

    th = threading.Thread(target=watch)
    th.start()
    summary = run_service((_Frame(i) for i in range(n)), _InstantPipeline(), conf=build_config(listen=[ep]),
                          key_prefix=key_prefix_for(RIG_ID), rig_id=RIG_ID, wait_subscriber_s=10.0)
    th.join(25)
    assert done.is_set() and summary.published == n
    ended = next(e for e in status if e["event"] == "source_ended")
    assert ended["frames"] == ended["published_samples"] == n


# ------------------------------------------------------------------------------------------ late joiners
def test_a_listener_started_late_gets_every_sample_from_the_history(clip300, tmp_path):
    """The issue's case: a subscriber started seconds after ``serve`` got 294 of 400 frames. ``listen`` (history,
    the default) started after 90 samples were measured gets all 300, each once, in order; ``listen --no-history``
    started at the same time gets the live ones only, without a gap."""
    ep, rec = loopback(), tmp_path / "rec.jsonl"
    with cli(tmp_path, "serve", "serve", "--rig", str(clip300["rig"]), "--sbs", str(clip300["video"]),
             "--rig-id", RIG_ID, "--listen", ep, "--record", str(rec), "--realtime") as server:
        assert wait_until(lambda: n_lines(rec) >= 90, 90), log_of(tmp_path, "serve")
        joined_at = n_lines(rec)
        with cli(tmp_path, "late", "listen", "--rig-id", RIG_ID, "--format", "json", "--connect", ep,
                 "--count", "300", "--timeout-s", "30") as late, \
                cli(tmp_path, "plain", "listen", "--rig-id", RIG_ID, "--format", "json", "--connect", ep,
                    "--no-history", "--timeout-s", "5") as plain:
            assert finished(server, 60, tmp_path, "serve") == 0, log_of(tmp_path, "serve")
            assert finished(late, 30, tmp_path, "late") == 0, log_of(tmp_path, "late")
            assert finished(plain, 30, tmp_path, "plain") == 0, log_of(tmp_path, "plain")
    records = read_jsonl(rec)
    late_seqs = [s["seq"] for s in read_jsonl(tmp_path / "late.out")]
    plain_seqs = [s["seq"] for s in read_jsonl(tmp_path / "plain.out")]
    assert late_seqs == list(range(300)) and [r["seq"] for r in records] == list(range(300))
    assert all(same_as_record(s, records[s["seq"]]) for s in read_jsonl(tmp_path / "late.out"))
    assert plain_seqs == list(range(plain_seqs[0], 300)) and plain_seqs[0] >= joined_at


# ------------------------------------------------------------------------------------------ failed starts
EXISTING = '{"schema": "suture_strain/v1", "frame": 0, "t_s": 0.0, "status": "lost", "reason": "earlier run"}\n'


def test_a_failed_start_leaves_an_existing_record_untouched(clip_png, tmp_path):
    """The listen port is taken: serve exits with 2 naming the problem, and the record of an earlier run is
    still there (it used to be truncated to 0 bytes before the session was opened)."""
    rec = tmp_path / "existing.jsonl"
    rec.write_text(EXISTING)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        ep = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        with cli(tmp_path, "serve", "serve", *png_args(clip_png), "--rig-id", RIG_ID, "--listen", ep,
                 "--record", str(rec)) as server:
            assert finished(server, 60, tmp_path, "serve") == 2, log_of(tmp_path, "serve")
    err = log_of(tmp_path, "serve")
    assert "cannot open the Zenoh session" in err and "Address already in use" in err and "Traceback" not in err
    assert rec.read_text() == EXISTING


def test_serve_gives_up_on_a_missing_router_after_the_connect_timeout(clip_png, tmp_path):
    """``serve --connect`` with no router used to wait forever: now at most --connect-timeout-s, then exit 2
    with a message naming the endpoint and the option; the record of an earlier run is untouched."""
    ep, rec = loopback(), tmp_path / "existing.jsonl"  # a free port: nobody listens there
    rec.write_text(EXISTING)
    t0 = time.monotonic()
    with cli(tmp_path, "serve", "serve", *png_args(clip_png), "--rig-id", RIG_ID, "--connect", ep,
             "--connect-timeout-s", "2", "--record", str(rec)) as server:
        assert finished(server, 60, tmp_path, "serve") == 2, log_of(tmp_path, "serve")
    assert time.monotonic() - t0 >= 2.0
    err = log_of(tmp_path, "serve")
    assert f"no Zenoh router answered at {ep} within 2 s" in err and "--connect-timeout-s" in err, err
    assert "Traceback" not in err and rec.read_text() == EXISTING


@pytest.mark.parametrize(("args", "message"), [
    (["--record", "out.txt"], "expected a file name ending in .jsonl or .json or .ndjson"),  # as measure --out
    (["--connect-timeout-s", "0"], "expected seconds > 0 or -1 (forever)"),
    (["--history-s", "-1"], "expected a finite number >= 0"),
])
def test_serve_refuses_bad_options_with_exit_2(clip_png, tmp_path, args, message):
    with cli(tmp_path, "serve", "serve", *png_args(clip_png), "--rig-id", RIG_ID, *args) as server:
        assert finished(server, 60, tmp_path, "serve") == 2
    assert message in log_of(tmp_path, "serve")


def test_serve_max_strain_sigma_is_measures_option(clip_png, tmp_path):
    """``serve --max-strain-sigma PCT`` bounds the ok frames' strain sigma as ``measure``'s does (in %, both runs
    with the worker process): a bound of 1e-6 % (far below any frame's sigma) turns every frame that would be ok
    into ``lost`` with the reason, a bound of 5 % lets them be ok; ``measure`` with the same bounds agrees frame by
    frame."""
    from stereo.estimator import MAX_SIGMA_STRAIN

    statuses = {}
    for bound in ("0.000001", "5"):
        rec, out = tmp_path / f"serve_{bound}.jsonl", tmp_path / f"measure_{bound}.jsonl"
        with cli(tmp_path, f"serve_{bound}", "serve", *png_args(clip_png), "--rig-id", RIG_ID, "--listen", loopback(),
                 "--tare-frames", "3", "--max-strain-sigma", bound, "--record", str(rec)) as server:
            assert finished(server, 120, tmp_path, f"serve_{bound}") == 0, log_of(tmp_path, f"serve_{bound}")
        with cli(tmp_path, f"measure_{bound}", "measure", *png_args(clip_png), "--tare-frames", "3",
                 "--max-strain-sigma", bound, "--out", str(out)) as measure:
            assert finished(measure, 120, tmp_path, f"measure_{bound}") == 0, log_of(tmp_path, f"measure_{bound}")
        served, measured = read_jsonl(rec), read_jsonl(out)
        assert len(served) == 24 and [r["status"] for r in served] == [r["status"] for r in measured]
        statuses[bound] = served
    tight, loose = statuses["0.000001"], statuses["5"]
    assert not any(r["status"] == "ok" for r in tight)
    ok_loose = [i for i, r in enumerate(loose) if r["status"] == "ok"]
    assert len(ok_loose) >= 10 and all(loose[i]["strain_sigma"] > 1e-8 for i in ok_loose)
    assert all("strain too uncertain" in tight[i]["reason"] for i in ok_loose)
    # the help's default is the pipeline's bound
    help_text = subprocess.run([sys.executable, "-m", "service.cli", "serve", "--help"], cwd=ROOT, env=ENV,
                               capture_output=True, text=True, check=True).stdout
    help_text = " ".join(help_text.split())
    assert "--max-strain-sigma PCT" in help_text and f"default {100 * MAX_SIGMA_STRAIN:g}:" in help_text


def test_serve_refuses_to_record_over_its_own_input(clip_png, tmp_path):
    video = tmp_path / "in.jsonl"  # a source named like a record: never overwritten
    video.write_bytes((clip_png["left"] / "000000.png").read_bytes())
    with cli(tmp_path, "serve", "serve", "--rig", str(clip_png["rig"]), "--left", str(video), "--right",
             str(clip_png["right"] / "*.png"), "--rig-id", RIG_ID, "--record", str(video)) as server:
        code = finished(server, 60, tmp_path, "serve")
    assert code == 2 and "is also an input source" in log_of(tmp_path, "serve")
    assert video.read_bytes() == (clip_png["left"] / "000000.png").read_bytes()


# ------------------------------------------------------------------------------------------ soak
SOAK_RIGS = ("soakA", "soakB", "soakC")


@pytest.mark.slow
def test_soak_three_serve_two_listen_router_restarted_twice_every_seq_accounted_for(clip300, tmp_path):
    """3 ``serve`` (the 300-frame clip in real time, ``--history-s 4``: 120 samples) and 2 ``listen --rig-id '*'``
    processes through a router-mode Zenoh session (what ``zenohd`` runs; the ``eclipse-zenoh`` package ships no
    router binary) that goes down twice mid-stream for ~1 s. Every ``seq`` of every rig is accounted for in each
    listener: received (once, in order) or reported missed (``samples_missed``)."""
    n = 300
    ep = f"tcp/127.0.0.1:{free_port()}"
    listeners = ("listen1", "listen2")
    recs = {r: tmp_path / f"{r}.jsonl" for r in SOAK_RIGS}
    router = zenoh.open(build_config(mode="router", listen=[ep]))
    outages = []
    try:
        with contextlib.ExitStack() as stack:
            procs = {name: stack.enter_context(cli(
                tmp_path, name, "listen", "--rig-id", "*", "--format", "json", "--status", "--connect", ep,
                "--connect-timeout-s", "30", "--count", str(len(SOAK_RIGS) * n), "--timeout-s", "60"))
                for name in listeners}
            procs |= {r: stack.enter_context(cli(
                tmp_path, r, "serve", "--rig", str(clip300["rig"]), "--sbs", str(clip300["video"]), "--rig-id", r,
                "--connect", ep, "--realtime", "--history-s", "4", "--record", str(recs[r]))) for r in SOAK_RIGS}
            logs = lambda: "".join(f"--- {name}:\n{log_of(tmp_path, name)}" for name in procs)  # noqa: E731
            # every rig streaming (after its start-up: imports, kernels) before the first outage
            assert wait_until(lambda: all(n_lines(recs[r]) >= 30 for r in SOAK_RIGS), 90), logs()
            for _ in range(2):
                at = {r: n_lines(recs[r]) for r in SOAK_RIGS}
                router.close()
                time.sleep(1.0)
                router = zenoh.open(build_config(mode="router", listen=[ep]))
                outages.append(at)
                # serve kept measuring meanwhile; each rig moves on before the next outage
                assert wait_until(lambda a=at: all(n_lines(recs[r]) >= min(a[r] + 60, n) for r in SOAK_RIGS), 30), \
                    logs()
            assert all(0 < at[r] < n - 30 for at in outages for r in SOAK_RIGS), outages  # mid-stream
            for name in (*SOAK_RIGS, *listeners):
                assert finished(procs[name], 60, tmp_path, name) == 0, logs()
    finally:
        router.close()
    for r in SOAK_RIGS:
        assert [x["seq"] for x in read_jsonl(recs[r])] == list(range(n)), r
    for name in listeners:
        out = read_jsonl(tmp_path / f"{name}.out")
        records = [StrainRecord.from_dict(x) for x in out if x.get("schema") == SCHEMA]
        missed = [x for x in out if x.get("event") == "samples_missed"]
        for r in SOAK_RIGS:
            seqs = [rec.seq for rec in records if rec.received["rig_id"] == r]
            n_missed = sum(x["missed_samples"] for x in missed if x["rig_id"] == r)
            assert seqs == sorted(set(seqs)), f"{name} {r}: a seq twice or out of order"
            assert len(seqs) + n_missed == n, f"{name} {r}: {len(seqs)} received, {n_missed} reported missed"
