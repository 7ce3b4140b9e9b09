"""Start-up of the ``suture-strain`` command: ``--help`` and ``measure`` up to its first record.

Each command runs in a fresh process (``runs`` times, interleaved, so a change of the machine's load hits every
line alike); the figures are the median and the minimum of the wall-clock time from the spawn. Baselines measured
in the same run, on the same interpreter: ``python -c pass`` (the interpreter alone), ``import numpy`` and the
heavy stack ``measure`` needed (``numpy, cv2, mrcal, numba, scipy.special``) and needs now (``numpy, cv2, mrcal,
numba`` and numba's CPU target, which imports ``scipy.linalg``). The machine is shared: compare a
command with the baselines of the same run, not with another run's figures.

``measure``: the time from the spawn to the first JSONL record on ``--out /dev/stdout`` (a tare record of frame 0:
imports, source and rig opened, the compiled kernels loaded from numba's cache, the first frame measured and
written), for mono (``--left``) and stereo (``--sbs --rig``) on a 4-frame rendered ``paper`` scene (1280x1024 per
view, FFV1). One untimed run of each first fills the kernel cache (a machine's first run compiles: 20-60 s).

Goals (issue 15): ``--help`` <= 0.3 s; ``measure`` first record <= 1 s with the kernels cached.

``--compare EXE``: the same commands of another installation (e.g. ``/tmp/old/.venv/bin/suture-strain`` of a
clone at an older commit, set up with ``./dev setup``), timed in the same runs, interleaved: before / after.

Usage: ``./dev run python bench/bench_startup.py [--runs N] [--compare EXE]``
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOAL_HELP_S = 0.3
GOAL_MEASURE_S = 1.0


def _exe() -> list[str]:
    """The console script next to this interpreter (as a user runs it), else ``python -m service.cli``."""
    script = Path(sys.executable).with_name("suture-strain")
    return [str(script)] if script.exists() else [sys.executable, "-m", "service.cli"]


def time_to_exit(cmd: list[str]) -> float:
    """Wall-clock seconds from the spawn to the exit of ``cmd`` (which must succeed)."""
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def kernel_cache_use(cmd: list[str]) -> tuple[int, int]:
    """(loaded, compiled): the kernels ``cmd`` loaded from numba's cache and those it compiled (and saved), read
    from ``NUMBA_DEBUG_CACHE=1``'s report (on stdout, so in a run of its own, untimed)."""
    done = subprocess.run(cmd, check=True, capture_output=True, text=True, env=dict(os.environ, NUMBA_DEBUG_CACHE="1"))
    lines = done.stdout.splitlines()
    return sum(v.startswith("[cache] data loaded") for v in lines), sum(
        v.startswith("[cache] data saved") for v in lines
    )


def time_to_first_line(cmd: list[str]) -> float:
    """Wall-clock seconds from the spawn to the first line ``cmd`` writes on stdout (then it runs to its end)."""
    t0 = time.perf_counter()
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL) as p:
        assert p.stdout is not None
        line = p.stdout.readline()
        dt = time.perf_counter() - t0
        p.stdout.read()
        rc = p.wait()
    if not line or rc != 0:
        raise RuntimeError(f"{' '.join(cmd)}: no record (exit {rc})")
    return dt


def _bytecode_state() -> str:
    """Whether imports read compiled bytecode (``./dev`` compiles it when PYTHONDONTWRITEBYTECODE is set)."""
    spec = importlib.util.find_spec("numpy")
    cached = (
        spec is not None and spec.origin is not None and Path(importlib.util.cache_from_source(spec.origin)).exists()
    )
    writes = "off" if sys.dont_write_bytecode else "on"
    return f"bytecode: numpy's {'cached' if cached else 'NOT cached'}, writing {writes}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7, help="runs of each command (default 7)")
    ap.add_argument("--keep", metavar="DIR", help="render the scene into DIR (kept; reused when present)")
    ap.add_argument("--compare", metavar="EXE", help="another installation's suture-strain, timed alongside")
    args = ap.parse_args()

    exe = _exe()
    py = sys.executable
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_startup_"))
    try:
        if not (tmp / "sbs.avi").exists():
            print(f"rendering 4 frames of 'paper' into {tmp} ...", file=sys.stderr, flush=True)
            subprocess.run(exe + ["-q", "render", "--preset", "paper", "--frames", "4", "--out", str(tmp)], check=True)
        left = tmp / "left.avi"
        if not left.exists():  # the left view alone, for mono
            subprocess.run(
                exe
                + [
                    "-q",
                    "render",
                    "--preset",
                    "paper",
                    "--frames",
                    "4",
                    "--layout",
                    "pair",
                    "--mono",
                    "--out",
                    str(tmp / "mono"),
                ],
                check=True,
            )
            shutil.move(tmp / "mono" / "left.avi", left)
        cases: list[tuple[str, list[str], str, float | None]] = [
            ("python -c pass", [py, "-c", "pass"], "exit", None),
            ("python -c 'import numpy'", [py, "-c", "import numpy"], "exit", None),
            (
                "python -c 'import numpy, cv2, mrcal, numba, scipy.special'",
                [py, "-c", "import numpy, cv2, mrcal, numba, scipy.special"],
                "exit",
                None,
            ),
            # what measure needs since issue 15's second pass: no scipy.special, but numba's CPU target (its
            # implementations, which import scipy.linalg for the BLAS check) before it loads a kernel
            (
                "python -c 'import numpy, cv2, mrcal, numba' + numba's CPU target",
                [
                    py,
                    "-c",
                    "import numpy, cv2, mrcal, numba; from numba.core.registry import cpu_target; "
                    "cpu_target.target_context.refresh()",
                ],
                "exit",
                None,
            ),
        ]
        cache: dict[str, tuple[int, int]] = {}
        installs = [("", exe)] + ([(" [compare]", [args.compare])] if args.compare else [])
        out = ["--out", "/dev/stdout", "--max-frames", "2"]
        for tag, x in installs:
            measure_mono = x + ["-q", "measure", "--left", str(left), "--rig", str(tmp / "rig")] + out
            measure_stereo = x + ["-q", "measure", "--sbs", str(tmp / "sbs.avi"), "--rig", str(tmp / "rig")] + out
            cases += [
                ("suture-strain --help" + tag, x + ["--help"], "exit", GOAL_HELP_S),
                ("suture-strain measure --help" + tag, x + ["measure", "--help"], "exit", GOAL_HELP_S),
                ("suture-strain render --help" + tag, x + ["render", "--help"], "exit", GOAL_HELP_S),
                ("suture-strain demo --help" + tag, x + ["demo", "--help"], "exit", GOAL_HELP_S),
                ("suture-strain calibrate --help" + tag, x + ["calibrate", "--help"], "exit", GOAL_HELP_S),
                ("suture-strain serve --help" + tag, x + ["serve", "--help"], "exit", GOAL_HELP_S),
                ("suture-strain listen --help" + tag, x + ["listen", "--help"], "exit", GOAL_HELP_S),
                ("measure mono: first record" + tag, measure_mono, "line", GOAL_MEASURE_S),
                ("measure stereo: first record" + tag, measure_stereo, "line", GOAL_MEASURE_S),
            ]
            print(f"filling the kernel cache of {x[0]} (untimed runs) ...", file=sys.stderr, flush=True)
            time_to_first_line(measure_mono)
            time_to_first_line(measure_stereo)
            for what, cmd in (("mono", measure_mono), ("stereo", measure_stereo)):
                cache[f"measure {what}{tag}"] = kernel_cache_use(cmd)
        times: dict[str, list[float]] = {name: [] for name, *_ in cases}
        load_before = os.getloadavg()
        for _ in range(args.runs):
            for name, cmd, kind, _goal in cases:
                times[name].append(time_to_exit(cmd) if kind == "exit" else time_to_first_line(cmd))
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)

    load = os.getloadavg()
    print(f"load average at the timed runs' start {load_before[0]:.1f} {load_before[1]:.1f} {load_before[2]:.1f}")
    for name, (loaded, compiled) in cache.items():
        print(f"{name}: {loaded} kernels loaded from numba's cache, {compiled} compiled (NUMBA_DEBUG_CACHE=1)")
    print(
        f"start-up, {args.runs} runs each, {os.cpu_count()} CPUs, load average {load[0]:.1f} {load[1]:.1f} "
        f"{load[2]:.1f}; {_bytecode_state()}"
    )
    base = statistics.median(times["python -c pass"])
    print(f"{'command':<62} {'median s':>9} {'min s':>7} {'- pass s':>9} {'goal s':>7}")
    failed = []
    for name, _cmd, _kind, goal in cases:
        med, lo = statistics.median(times[name]), min(times[name])
        verdict = ""
        if goal is not None:
            verdict = f"{goal:>7.2f} " + ("ok" if med <= goal else "MISSED")
            if med > goal:
                failed.append(name)
        print(f"{name:<62} {med:>9.3f} {lo:>7.3f} {med - base:>9.3f} {verdict}")
    if failed:
        print("goal missed (median) by: " + ", ".join(failed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
