"""Zenoh latency of the real ``serve`` under its frame loop, against a minimal publisher measured in the same run.

What runs (separate processes, loopback, scouting off):

- ``serve``: ``suture-strain serve --realtime --wait-subscriber`` on a rendered 1280x1024-per-eye stereo clip
  (the ``oblique`` preset, side-by-side MJPG, its true rig): the real source, decoder, trackers, stereo stage and
  publisher, at the clip's frame rate (``--fps``, default 30); the measurement in its worker process (default).
  By default (2 or more CPUs) the worker's threads run on all CPUs but the lowest-numbered one at ``SCHED_IDLE``
  and ``serve``'s own threads (the frame loop, Zenoh's I/O threads) on that one (``--compute-cpus auto
  --service-cpus auto --compute-priority idle``).
- ``serve-all-cpus``: ``--compute-cpus all --service-cpus all --compute-priority normal`` (every thread on every
  CPU at its normal priority: the behaviour before the split), the A/B of the whole change.
- ``serve-compute-normal``: the default CPU split with the worker at its normal priority
  (``--compute-priority normal``): the A/B of ``SCHED_IDLE``.
- ``serve-decoder-idle``: ``--decoder-priority idle`` (the worker's decoder thread at ``SCHED_IDLE``):
  the A/B of the decoder's priority (latency and frames/s).
- ``serve-in-process``: the same with ``--measure-in-process`` (decode and measurement in the serve process,
  as before the worker).
- ``minimal``: a minimal zenoh-python publisher (``declare_publisher`` + ``put`` of a JSON of the same size,
  express, nothing else in the process) at the same rate: the baseline.
- ``minimal+serve``: the minimal publisher again, *while* ``serve`` runs (same machine load, another process).
- ``--variant NAME="ARGS"``: more serve scenarios (extra ``serve`` options, ``ENV:VAR=VALUE`` environment).

Each publisher is read by an independent subscriber process (a plain Zenoh subscriber that stamps
``time.time_ns()`` in its callback). Printed per scenario: publish -> receive (``t_publish_ns`` -> receive) and,
for ``serve``, capture -> publish (``t_capture_ns`` -> ``t_publish_ns``: the processing of the frame included),
p50 / p90 / p99 / max in ms, lost samples, the frames per second delivered (throughput), the machine's load
average before and after, and the ratio of the p99s to the minimal publisher's of the same repeat; then, per serve
scenario, each hand-off (``serve --latency-trace``): capture -> the worker sent the record (the measurement),
the pipe, the relay to the frame loop, the frame loop -> the stamp, the put call, put returned -> receive.
The machine is shared: repeat (``--repeats``), read ranges and compare with the minimal publisher of the same run.
``BENCH_KEEP=DIR`` keeps each serve scenario's trace, subscriber rows and log (for ``perf sched`` analyses).

    ./dev run python bench/bench_latency.py [--frames 300] [--fps 30] [--repeats 3] [--only serve minimal]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
KEY = "suture_strain/*/v1/strain"
#: A record of the size serve publishes (6 markers, stereo), for the minimal publisher.
_RECORD = {"schema": "suture_strain/v1", "frame": 0, "t_s": 0.0, "status": "ok", "reason": "", "strain": 0.0123,
           "strain_sigma": 0.0002, "segment_strains": [0.0123] * 5, "length_mm": 20.2, "reference_length_mm": 20.0,
           "angle_deg": 31.5, "markers_mm": [[1.234567, -2.345678, 61.23456]] * 6,
           "markers_px_left": [[612.345678, 498.765432]] * 6, "markers_px_right": [[503.456789, 498.876543]] * 6,
           "visible_strain_left": -0.1, "visible_strain_right": -0.1, "residual_px": 0.05}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def _conf(*, listen: str | None = None, connect: str | None = None):
    from service.zenoh_config import build_config

    return build_config(listen=[listen] if listen else None, connect=[connect] if connect else None,
                        connect_timeout_s=30.0)


# ------------------------------------------------------------------------------------------ roles
def subscriber_main(ep: str, n: int, out: str, timeout_s: float) -> None:
    """Receive ``n`` samples (or give up after ``timeout_s``), write ``[{seq, t_rx, ...}]`` as JSON."""
    import zenoh

    got: list[tuple[int, bytes]] = []
    with zenoh.open(_conf(connect=ep)) as s:
        s.declare_subscriber(KEY, lambda x: got.append((time.time_ns(), x.payload.to_bytes())))
        deadline = time.monotonic() + timeout_s
        while len(got) < n and time.monotonic() < deadline:
            time.sleep(0.05)
    rows = []
    for t_rx, payload in got:
        d = json.loads(payload)
        rows.append({"seq": d["seq"], "t_rx": t_rx, "t_publish_ns": d["t_publish_ns"],
                     "t_capture_ns": d["t_capture_ns"]})
    Path(out).write_text(json.dumps(rows))


def minimal_main(ep: str, n: int, fps: float, express: bool = True) -> None:
    """The baseline: declare a publisher, wait for the subscriber, put ``n`` JSON records at ``fps``."""
    import zenoh

    with zenoh.open(_conf(listen=ep)) as s:
        pub = s.declare_publisher("suture_strain/minimal/v1/strain", express=express)
        deadline = time.monotonic() + 30
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        t0 = time.monotonic()
        for i in range(n):
            delay = t0 + i / fps - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            t = time.time_ns()
            pub.put(json.dumps({**_RECORD, "frame": i, "seq": i, "t_capture_ns": t, "t_publish_ns": t}))
        time.sleep(0.5)


# ------------------------------------------------------------------------------------------ driver
def _stats(values_ms: list[float]) -> dict[str, float]:
    v = np.asarray(values_ms, float)
    if v.size == 0:
        return {}
    return {k: round(float(np.percentile(v, q)), 3) for k, q in (("p50", 50), ("p90", 90), ("p99", 99))} | \
        {"max": round(float(v.max()), 3)}


def _spawn(*args: str, env: dict[str, str] | None = None, **kw) -> subprocess.Popen:
    """A child in its own session, like an independent program (Linux autogroups: its own CPU share, not the
    bench's or serve's)."""
    return subprocess.Popen([sys.executable, *args], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}, start_new_session=True, **kw)


def _subscriber(ep: str, n: int, out: Path, timeout_s: float) -> subprocess.Popen:
    return _spawn(__file__, "--role", "sub", "--ep", ep, "--n", str(n), "--out", str(out),
                  "--timeout-s", str(timeout_s))


#: The legs of a ``serve`` sample, from ``serve --latency-trace`` joined with the subscriber's receive time:
#: (name, from, to). ``t_sent_ns`` / ``t_received_ns`` are 0 in-process (those legs are then left out).
LEGS = (
    ("measure (capture -> worker sent)", "t_capture_ns", "t_sent_ns"),
    ("pipe (worker sent -> service read)", "t_sent_ns", "t_received_ns"),
    ("to loop (service read -> frame loop)", "t_received_ns", "t_loop_ns"),
    ("loop -> stamp", "t_loop_ns", "t_publish_ns"),
    ("put call (stamp -> put returned)", "t_publish_ns", "t_put_returned_ns"),
    ("put returned -> receive", "t_put_returned_ns", "t_rx"),
    ("publish -> receive", "t_publish_ns", "t_rx"),
)


def _legs(rows: list[dict], trace: list[dict]) -> dict[str, dict[str, float]]:
    """The distribution of each leg (ms) over the samples both the trace and the subscriber have."""
    rx = {r["seq"]: r["t_rx"] for r in rows}
    joined = [{**t, "t_rx": rx[t["seq"]]} for t in trace if t["seq"] in rx]
    out = {}
    for name, a, b in LEGS:
        values = [(j[b] - j[a]) / 1e6 for j in joined if j.get(a) and j.get(b)]
        if values:
            out[name] = _stats(values)
    return out


def _result(name: str, rows_path: Path, n: int, load_before: str, trace_path: Path | None = None) -> dict:
    """One scenario's figures; ``trace_path`` (``serve --latency-trace``) marks a serve scenario."""
    rows = json.loads(rows_path.read_text()) if rows_path.exists() else []
    out = {"scenario": name, "samples": n, "received": len(rows), "lost": n - len({r["seq"] for r in rows}),
           "load_before": load_before, "load_after": _load(),
           "publish_to_receive_ms": _stats([(r["t_rx"] - r["t_publish_ns"]) / 1e6 for r in rows])}
    if trace_path is not None:
        out["capture_to_receive_ms"] = _stats([(r["t_rx"] - r["t_capture_ns"]) / 1e6 for r in rows])
        out["capture_to_publish_ms"] = _stats([(r["t_publish_ns"] - r["t_capture_ns"]) / 1e6 for r in rows])
    if trace_path is not None and trace_path.exists():
        trace = json.loads(trace_path.read_text())
        out["legs_ms"] = _legs(rows, trace)
        caps = sorted(t["t_capture_ns"] for t in trace)
        if len(caps) > 1:  # throughput: frames delivered per second of the run (the clip's rate if it kept up)
            out["frames_per_s"] = round((len(caps) - 1) / ((caps[-1] - caps[0]) / 1e9), 2)
    return out


def run_minimal(tmp: Path, n: int, fps: float, tag: str, *, express: bool = True
                ) -> tuple[subprocess.Popen, subprocess.Popen]:
    """A minimal publisher and its subscriber (processes); results in ``tmp/<tag>.json``."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    sub = _subscriber(ep, n, tmp / f"{tag}.json", timeout_s=n / fps + 60)
    pub = _spawn(__file__, "--role", "minimal", "--ep", ep, "--n", str(n), "--fps", str(fps),
                 *([] if express else ["--batched"]))
    return sub, pub


def run_serve(tmp: Path, clip: dict, n: int, fps: float, *, with_minimal: bool, name: str = "serve",
              serve_args: tuple[str, ...] = (), env: dict[str, str] | None = None) -> list[dict]:
    """``serve`` with its subscriber (and optionally a minimal publisher with its own subscriber meanwhile)."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    load = _load()
    sub = _subscriber(ep, n, tmp / "serve.json", timeout_s=n / fps + 120)
    time.sleep(0.5)
    log = open(tmp / "serve.log", "w")  # noqa: SIM115 - closed below
    serve = _spawn("-m", "service.cli", "serve", "--rig", str(clip["rig"]), "--sbs", str(clip["video"]),
                   "--rig-id", "bench", "--listen", ep, "--realtime", "--wait-subscriber", "--fps", str(fps),
                   "--latency-trace", str(tmp / "trace.json"), *serve_args, stdout=log, stderr=log, env=env)
    extra = []
    if with_minimal:  # once serve streams (after its start-up and warm-up), for 60 % of its run
        deadline = time.monotonic() + 120
        while "kernels ready" not in (tmp / "serve.log").read_text() and serve.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(1.0)
        extra = [run_minimal(tmp, int(0.6 * n), fps, "minimal_serve")]
    timed_out = []
    for p in (serve, sub, *[q for pair in extra for q in pair]):
        try:
            p.wait(timeout=n / fps + 180)
        except subprocess.TimeoutExpired:  # a scenario that hangs is reported, the others still run
            timed_out.append(p.pid)
            p.kill()
            p.wait()
    log.close()
    if timed_out:
        print(f"# {name}: processes {timed_out} did not end within {n / fps + 180:g} s and were killed",
              file=sys.stderr)
    results = [_result(name, tmp / "serve.json", n, load, tmp / "trace.json")]
    if serve.returncode != 0 or not results[0]["received"]:  # say why instead of an empty line
        print(f"# {name}: serve exited with {serve.returncode}, its subscriber got {results[0]['received']} "
              f"samples; serve's log:\n{(tmp / 'serve.log').read_text()[-3000:]}", file=sys.stderr)
    results[0]["pids"] = {"serve": serve.pid, "subscriber": sub.pid}
    keep = os.environ.get("BENCH_KEEP")  # diagnostics: keep the trace and the subscriber's rows
    if keep:
        import shutil

        Path(keep).mkdir(parents=True, exist_ok=True)
        for f in ("trace.json", "serve.json", "serve.log"):
            if (tmp / f).exists():
                shutil.copy(tmp / f, Path(keep) / f"{name}_{f}")
        clock = {"wall_minus_mono_ns": time.time_ns() - time.monotonic_ns(), **results[0]["pids"]}
        (Path(keep) / f"{name}_clock.json").write_text(json.dumps(clock))
    if with_minimal:
        results.append(_result("minimal+serve", tmp / "minimal_serve.json", int(0.6 * n), load))
    return results


def _clip(work: Path, frames: int, fps: float) -> dict:
    from service.synthetic import preset, write_scenario

    d = work / f"oblique_{frames}_{fps:g}"
    if not (d / "sbs.avi").exists():
        print(f"# rendering {frames} frames of the oblique preset (1280x1024 per eye, MJPG) into {d} ...",
              file=sys.stderr, flush=True)
        write_scenario(preset("oblique", n_frames=frames, fps=fps), d, layout="sbs", codec="MJPG")
    return {"rig": d / "rig", "video": d / "sbs.avi"}


def _variant(text: str) -> tuple[str, tuple[str, ...], dict[str, str]]:
    """``NAME=ARGS``: a serve scenario with extra arguments; ``ENV:K=V`` tokens set environment variables."""
    import shlex

    name, _, rest = text.partition("=")
    tokens = shlex.split(rest)
    env = dict(t[4:].split("=", 1) for t in tokens if t.startswith("ENV:"))
    return name, tuple(t for t in tokens if not t.startswith("ENV:")), env


def _print_summary(summary: list[list[dict]]) -> None:
    print("# repeat scenario             publish->receive p50 / p90 / p99 / max ms  (p99 / minimal p99)   "
          "capture->publish p50 / p99   capture->receive p50 / p99 ms   lost   frames/s   load before -> after")
    for results in summary:
        for r in results:
            pr, cp = r["publish_to_receive_ms"], r.get("capture_to_publish_ms", {})
            cr = r.get("capture_to_receive_ms", {})
            cap = f"{cp['p50']:.2f} / {cp['p99']:.2f}" if cp else "-"
            e2e = f"{cr['p50']:.2f} / {cr['p99']:.2f}" if cr else "-"
            fps = f"{r['frames_per_s']:.2f}" if "frames_per_s" in r else "-"
            print(f"# {r['repeat']:>6} {r['scenario']:<20} {pr.get('p50', 0):.3f} / {pr.get('p90', 0):.3f} / "
                  f"{pr.get('p99', 0):.3f} / {pr.get('max', 0):.3f}  ({r['p99_vs_minimal']}x)   {cap:>14}   "
                  f"{e2e:>14}   {r['lost']}/{r['samples']}   {fps:>6}   {r['load_before']} -> {r['load_after']}")
    print("# per leg (serve --latency-trace + the subscriber's receive time), ms: p50 / p90 / p99 / max")
    for results in summary:
        for r in results:
            for leg, st in r.get("legs_ms", {}).items():
                print(f"# {r['repeat']:>6} {r['scenario']:<20} {leg:<38} {st['p50']:.3f} / {st['p90']:.3f} / "
                      f"{st['p99']:.3f} / {st['max']:.3f}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300, help="frames of the clip (default 300 = 10 s at 30 frames/s)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate (default 30)")
    p.add_argument("--repeats", type=int, default=1, help="repeat the scenarios (the machine is shared)")
    p.add_argument("--work", default="/tmp/suture_strain_bench_latency", help="where the clip is rendered (kept)")
    p.add_argument("--only", nargs="+", metavar="SCENARIO",
                   help="run only these scenarios (minimal, serve, serve-in-process, or a --variant's name); "
                        "minimal+serve runs with serve")
    p.add_argument("--variant", action="append", default=[], metavar="NAME=ARGS",
                   help="an extra serve scenario: NAME=\"--serve-option ... ENV:VAR=VALUE ...\" (repeatable)")
    p.add_argument("--batched", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--role", default="main", help=argparse.SUPPRESS)
    p.add_argument("--ep", help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--out", help=argparse.SUPPRESS)
    p.add_argument("--timeout-s", type=float, default=60.0, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.role == "sub":
        subscriber_main(a.ep, a.n, a.out, a.timeout_s)
        return 0
    if a.role == "minimal":
        minimal_main(a.ep, a.n, a.fps, express=not a.batched)
        return 0

    import tempfile

    serves = [("serve", (), {}),
              ("serve-all-cpus", ("--compute-cpus", "all", "--service-cpus", "all", "--compute-priority", "normal"),
               {}),
              ("serve-compute-normal", ("--compute-priority", "normal"), {}),
              ("serve-decoder-idle", ("--decoder-priority", "idle"), {}),
              ("serve-in-process", ("--measure-in-process",), {})] + [_variant(v) for v in a.variant]
    wanted = set(a.only or ["minimal", *(v[0] for v in serves)])
    clip = _clip(Path(a.work), a.frames, a.fps)
    summary = []
    for rep in range(a.repeats):
        results = []
        for name in ("minimal", "minimal-batched"):
            if name not in wanted:
                continue
            with tempfile.TemporaryDirectory() as d:
                tmp = Path(d)
                load = _load()
                sub, pub = run_minimal(tmp, a.frames, a.fps, "minimal", express=name == "minimal")
                pub.wait(timeout=a.frames / a.fps + 60)
                sub.wait(timeout=60)
                results.append(_result(name, tmp / "minimal.json", a.frames, load))
        for name, serve_args, env in serves:
            if name in wanted:
                with tempfile.TemporaryDirectory() as d:
                    results += run_serve(Path(d), clip, a.frames, a.fps, with_minimal=name == "serve", name=name,
                                         serve_args=serve_args, env=env)
        base = results[0]["publish_to_receive_ms"].get("p99") if results[0]["scenario"] == "minimal" else None
        for r in results:
            r["repeat"] = rep
            p99 = r["publish_to_receive_ms"].get("p99")
            r["p99_vs_minimal"] = round(p99 / base, 2) if base and p99 else None
            print(json.dumps(r), flush=True)
        summary.append(results)
    _print_summary(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
