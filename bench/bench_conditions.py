"""Benchmark of issue 10: the production pipeline under adverse conditions and randomised looks.

Run:  ./dev run python bench/bench_conditions.py [--quick] [--scale S] [--frames N] [--seeds K] [--only A,B]
                                                 [--json OUT.json]

One row per condition of ``service.synthetic.conditions`` (on the ``oblique`` motion, default look), the
``oblique`` and ``rigid`` presets (default look: the README's figures), one row per randomised look
(``Look.random(seed)`` on ``oblique``, seeds 0..K-1) and the randomised family pooled. Each row is
``service.synthetic.evaluate.run_condition``: rendered frames -> the same ``service.pipeline.Pipeline`` as
``measure --rig`` (tare 10 frames) -> scored against the ground truth (definitions there). The last column lists
the goals of issue 10 the row misses (``check_goals``); ``ok`` when it meets them all.

``--quick``: half-size images (640x512, the same geometry in mm), 150 frames per row, 5 seeds (a few minutes);
the default is the full 1280x1024 rig and the presets' full length (421 frames; slow: ~0.5 s of rendering per
stereo frame at full size on a loaded machine). Strain in percent (display only).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections import Counter

import numpy as np

from service.synthetic.conditions import CONDITION_NAMES
from service.synthetic.evaluate import ConditionResult, _score_arrays, check_goals, run_condition

ROWS_PRESETS = ("oblique", "rigid")


def _pct(x: float, nd: int = 3) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.{nd}f}"


def _statuses(c: dict) -> str:
    return " ".join(f"{k}:{v}" for k, v in sorted(c.items(), key=lambda kv: -kv[1]))


HEAD = (f"{'row':<22} {'frames':>6} {'cover%':>7} {'vis3ok%':>7} {'RMSE%':>7} {'max%':>7} {'wrong':>5} "
        f"{'in2s%':>6} {'>4s%':>5} {'MDS%':>6} {'fps':>6}  statuses | goals not met")


def _line(label: str, r: ConditionResult) -> str:
    goals = check_goals(r)
    return (f"{label:<22} {r.frames:>6} {_pct(r.coverage, 1):>7} {_pct(r.visible3_ok, 1):>7} {_pct(r.rmse, 4):>7} "
            f"{_pct(r.max_error):>7} {r.wrong_ok:>5} {_pct(r.within_2sigma, 1):>6} {_pct(r.beyond_4sigma, 1):>5} "
            f"{_pct(r.mds):>6} {r.processing_fps:>6.1f}  {_statuses(r.counts)} | "
            + ("ok" if not goals else "; ".join(goals)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="half-size images, 150 frames per row, 5 seeds")
    ap.add_argument("--scale", type=float, help="image size relative to 1280x1024 (default 1, --quick 0.5)")
    ap.add_argument("--frames", type=int, help="frames per row (default: the scenario's own; --quick 150)")
    ap.add_argument("--seeds", type=int, default=5, help="randomised looks (seeds 0..K-1; default 5)")
    ap.add_argument("--only", help="comma-separated rows: condition names, oblique, rigid, random")
    ap.add_argument("--json", metavar="OUT", help="write every row's figures (and per-frame arrays) as JSON")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    scale = args.scale if args.scale is not None else (0.5 if args.quick else 1.0)
    frames = args.frames if args.frames is not None else (150 if args.quick else None)
    only = set(args.only.split(",")) if args.only else None
    rows = [n for n in (*CONDITION_NAMES, *ROWS_PRESETS, "random") if only is None or n in only]
    print(f"bench_conditions: scale {scale:g} ({int(round(1280 * scale))}x{int(round(1024 * scale))} per eye), "
          f"frames {frames or 'full'}, {args.seeds} random seeds; strain in %")
    print("cover = ok / frames after the tare; vis3ok = ok among frames with >= 3 markers visible in both views; "
          "wrong = ok frames off by > 0.2 %; in2s / >4s = ok errors within 2 / beyond 4 sigma; MDS = 3 std in holds;"
          " fps = pipeline (tracking + stereo) frames/s")
    print(HEAD)
    out, t_all = [], time.perf_counter()
    random_results = []
    for name in rows:
        seeds = range(args.seeds) if name == "random" else (0,)
        for seed in seeds:
            t0 = time.perf_counter()
            r = run_condition(name, seed=seed, n_frames=frames, scale=scale)
            label = f"random {seed}" if name == "random" else name
            print(_line(label, r) + f"  [{time.perf_counter() - t0:.0f} s]", flush=True)
            if name == "random":
                print(f"{'':<22} {r.look}", flush=True)
                random_results.append(r)
            out.append(r)
    if random_results:
        pooled = _pool(random_results)
        print(_line(f"random family ({len(random_results)})", pooled), flush=True)
        out.append(pooled)
    print(f"total {time.perf_counter() - t_all:.0f} s")
    n_met = sum(1 for r in out if not check_goals(r))
    print(f"goals met in {n_met} of {len(out)} rows")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump([{**r.summary(), "goals_not_met": check_goals(r), "status": r.status, "reason": r.reason,
                        "strain": [None if not math.isfinite(v) else v for v in r.strain],
                        "truth": list(map(float, r.truth)),
                        "sigma": [None if not math.isfinite(v) else v for v in r.sigma],
                        "n_visible_both": list(map(int, r.n_visible_both))} for r in out], fh)
    return 0


def _pool(results: list[ConditionResult]) -> ConditionResult:
    """The randomised family as one row: the per-frame arrays of its runs concatenated (holds stay per run)."""
    return _score_arrays(
        "random", seed=-1, scale=results[0].scale, look=f"{len(results)} random looks", condition="none",
        status=[s for r in results for s in r.status], reason=[s for r in results for s in r.reason],
        strain=np.concatenate([r.strain for r in results]), sigma=np.concatenate([r.sigma for r in results]),
        truth=np.concatenate([r.truth for r in results]),
        n_visible_both=np.concatenate([r.n_visible_both for r in results]),
        after=np.concatenate([_after(r) for r in results]),
        run_id=np.concatenate([np.full(r.frames, k) for k, r in enumerate(results)]),
        processing_fps=float(np.mean([r.processing_fps for r in results])),
        render_s=float(sum(r.render_s for r in results)),
        tare_end=0 if all(r.tare_end is not None for r in results) else None,
        counts=dict(sum((Counter(r.counts) for r in results), Counter())))


def _after(r: ConditionResult) -> np.ndarray:
    a = np.zeros(r.frames, dtype=bool)
    if r.tare_end is not None:
        a[r.tare_end:] = True
    return a


if __name__ == "__main__":
    sys.exit(main())
