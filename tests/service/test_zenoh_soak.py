"""Soak: 3 ``serve`` and 2 ``listen`` processes through a router-mode Zenoh session restarted twice.

Real subprocesses (``python -m service.cli``), the real pipeline on a rendered 320x256 oblique clip served
in real time, loopback only, scouting off, every wait bounded. The router is a Zenoh session opened in
``mode: router`` in this process (what ``zenohd`` runs; the ``eclipse-zenoh`` package ships no router
binary). It goes down twice mid-stream for about a second. Afterwards every ``seq`` of every rig must be
accounted for in each listener: received (once, in order) or reported missed (``samples_missed``).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from service.schema import StrainRecord
from service.synthetic import SyntheticRig, preset, write_scenario
from service.zenoh_config import build_config

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
RIGS = ("soakA", "soakB", "soakC")
N_FRAMES = 300  # 10 s at 30 frames/s
HISTORY_S = 4.0  # a cache of 120 samples: the ~1 s outages (plus reconnection) fit in it


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(cond, timeout_s: float, period_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(period_s)
    return cond()


def _lines(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(x) for x in path.read_text(encoding="utf-8").splitlines(keepends=True) if x.endswith("\n")]


@contextlib.contextmanager
def _procs(tmp_path: Path, specs: dict[str, list[str]]) -> Iterator[dict[str, subprocess.Popen]]:
    """Start ``python -m service.cli ARGS`` per name (stdout/stderr in files); never leave one running."""
    procs, files = {}, []
    try:
        for name, args in specs.items():
            out = open(tmp_path / f"{name}.out", "w")  # noqa: SIM115 - closed below
            err = open(tmp_path / f"{name}.err", "w")  # noqa: SIM115
            files += [out, err]
            procs[name] = subprocess.Popen([sys.executable, "-m", "service.cli", *args], cwd=ROOT, env=ENV,
                                           stdout=out, stderr=err)
        yield procs
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for f in files:
            f.close()


def _log(tmp_path: Path, name: str) -> str:
    return f"--- {name}:\n" + (tmp_path / f"{name}.err").read_text()[-2000:]


@pytest.mark.slow
def test_three_rigs_two_listeners_router_restarted_twice_every_seq_accounted_for(tmp_path):
    rig = SyntheticRig.endoscope(width_px=320, height_px=256, f_px=275.0)
    clip = write_scenario(preset("oblique", rig=rig, n_frames=N_FRAMES), tmp_path / "clip", layout="sbs",
                          codec="MJPG")
    ep = f"tcp/127.0.0.1:{_free_port()}"
    listeners = ("listen1", "listen2")
    specs = {name: ["listen", "--rig-id", "*", "--format", "json", "--status", "--connect", ep,
                    "--connect-timeout-s", "30", "--count", str(len(RIGS) * N_FRAMES), "--timeout-s", "60"]
             for name in listeners}
    specs.update({rig_id: ["serve", "--rig", str(clip["rig"]), "--sbs", str(clip["video"]), "--rig-id", rig_id,
                           "--connect", ep, "--realtime", "--history-s", str(HISTORY_S),
                           "--record", str(tmp_path / f"{rig_id}.jsonl")] for rig_id in RIGS})
    router = zenoh.open(build_config(mode="router", listen=[ep]))
    restarts = []
    try:
        with _procs(tmp_path, specs) as procs:
            logs = lambda: "\n".join(_log(tmp_path, n) for n in procs)  # noqa: E731

            def recorded(rig_id: str) -> int:
                return len(_lines(tmp_path / f"{rig_id}.jsonl"))

            # every rig streaming (after its start-up: imports, kernels) before the first outage
            assert _wait(lambda: all(recorded(r) >= 30 for r in RIGS), 90), logs()
            for _ in range(2):
                at = {r: recorded(r) for r in RIGS}
                router.close()
                time.sleep(1.0)
                router = zenoh.open(build_config(mode="router", listen=[ep]))
                restarts.append(at)
                # serve kept measuring meanwhile; wait until each rig has moved on before the next outage
                assert _wait(lambda a=at: all(recorded(r) >= min(a[r] + 60, N_FRAMES) for r in RIGS), 30), logs()
            assert all(0 < at[r] < N_FRAMES - 30 for at in restarts for r in RIGS), restarts  # mid-stream
            for rig_id in RIGS:
                assert _wait(lambda p=procs[rig_id]: p.poll() is not None, 60), logs()
                assert procs[rig_id].returncode == 0, _log(tmp_path, rig_id)
            for name in listeners:
                assert _wait(lambda p=procs[name]: p.poll() is not None, 30), logs()
                assert procs[name].returncode == 0, _log(tmp_path, name)
    finally:
        router.close()

    for rig_id in RIGS:
        assert [r["seq"] for r in _lines(tmp_path / f"{rig_id}.jsonl")] == list(range(N_FRAMES)), rig_id
    for name in listeners:
        out = _lines(tmp_path / f"{name}.out")
        records = [StrainRecord.from_dict(x) for x in out if x.get("schema") == "suture_strain/v1"]
        missed = [x for x in out if x.get("event") == "samples_missed"]
        for rig_id in RIGS:
            seqs = [r.seq for r in records if r.received["rig_id"] == rig_id]
            n_missed = sum(x["missed_samples"] for x in missed if x["rig_id"] == rig_id)
            assert seqs == sorted(set(seqs)), f"{name} {rig_id}: a seq twice or out of order"
            assert len(seqs) + n_missed == N_FRAMES, f"{name} {rig_id}: {len(seqs)} received, {n_missed} missed"
