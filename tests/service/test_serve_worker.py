"""``serve``'s measurement process: a session of its own, the same records as in-process, tare, stop.

Input: the synthetic renderer's oblique suture on a 320x256 stereo rig (its true camera models as the rig),
12 frames as left/right PNG sequences. The worker is a real spawned process (the numba kernels cached).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from service.pipeline import pipeline_from_args
from service.serve_worker import MeasurementProcess
from service.sources import open_source
from service.synthetic import SyntheticRig, preset, write_scenario
from stereo.rig import Rig


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> dict[str, Path]:
    rig = SyntheticRig.endoscope(width_px=320, height_px=256, f_px=275.0)
    return write_scenario(preset("oblique", rig=rig, n_frames=12), tmp_path_factory.mktemp("worker_clip"),
                          layout="png")


def _source_kwargs(clip: dict[str, Path]) -> dict:
    return {"left": str(clip["left"] / "*.png"), "right": str(clip["right"] / "*.png"), "fps": 30.0}


def test_the_worker_runs_in_its_own_session_and_measures_what_the_in_process_pipeline_measures(clip):
    # max_strain_sigma lifted (a fraction): the small clip's frames are less precise than the 0.05 % bound, and
    # the point here is the same numbers from the worker, so ok frames are wanted
    args = {"rig": str(clip["rig"]), "tare_frames": 3, "max_strain_sigma": 0.01}
    src = open_source(**_source_kwargs(clip), prefetch=0)
    with src:
        pipeline = pipeline_from_args(type("A", (), args)(), src, rig=Rig.load(clip["rig"]))
        expected = [dict(pipeline.process(f).to_dict()) for f in src]
    assert len(expected) == 12 and sum(r["status"] == "ok" for r in expected) >= 6  # the clip is measurable

    with MeasurementProcess(_source_kwargs(clip), args, str(clip["rig"]), stereo=True, live=False,
                            fps=30.0) as worker:
        worker.wait_ready(timeout_s=240)
        pid = worker._proc.pid  # noqa: SLF001 - the point of the design: a session (scheduling group) of its own
        assert os.getsid(pid) == pid != os.getsid(0)
        frames = list(worker)
        assert worker.end_reason is None
    assert not worker._proc.is_alive()  # noqa: SLF001
    assert [f.index for f in frames] == list(range(12)) and all(f.error is None for f in frames)
    got = [worker.process(f) for f in frames]
    for a, b in zip(got, expected, strict=True):
        assert a["frame"] == b["frame"] and a["status"] == b["status"] and a["reason"] == b["reason"]
        if b["strain"] is None:
            assert a["strain"] is None
        else:  # the same code on the same frames: the same number
            assert a["strain"] == pytest.approx(b["strain"], abs=1e-12)


def test_a_tare_request_reaches_the_worker_and_a_closed_worker_refuses_it(clip):
    args = {"rig": str(clip["rig"]), "reference_length_mm": 40.0}
    paced = {**_source_kwargs(clip), "realtime": True}  # 30 frames/s: the worker is still measuring at the tare
    worker = MeasurementProcess(paced, args, str(clip["rig"]), stereo=True, live=False, fps=30.0)
    try:
        worker.wait_ready(timeout_s=240)
        it = iter(worker)
        first = next(it)
        assert worker.process(first)["reference_length_mm"] == 40.0
        ref = worker.tare()  # answered by the worker between two frames
        assert ref is None or ref > 0
        rest = list(it)
        assert [f.index for f in rest] == list(range(1, 12))
    finally:
        worker.close()
    with pytest.raises(Exception, match="not running"):
        worker.tare()


def test_a_source_the_worker_cannot_open_is_a_clear_error(tmp_path, clip):
    worker = MeasurementProcess({"left": str(tmp_path / "none*.png"), "right": str(tmp_path / "none*.png")},
                                {"rig": str(clip["rig"])}, str(clip["rig"]), stereo=True, live=False, fps=30.0)
    try:
        with pytest.raises(Exception, match="could not start: .*none"):
            worker.wait_ready(timeout_s=120)
    finally:
        worker.close()


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE") or not hasattr(os, "sched_setaffinity"),
                    reason="thread scheduling policies and affinity are Linux-only")
def test_every_worker_thread_gets_the_compute_priority_and_cpus_asked(clip):
    """``serve --compute-priority/--compute-cpus``: every thread of the worker (its measuring thread, the source's
    decode-ahead thread, any library pool) runs at that priority on those CPUs; the service's own are unchanged.
    (One worker start: the other priorities go through the same call, ``test_compute_sched.py``.)"""
    from service.compute_sched import ComputeSched, available_cpus, thread_sched

    cpus = frozenset({max(available_cpus())})
    me = thread_sched(0)
    paced = {**_source_kwargs(clip), "realtime": True}  # 30 frames/s: the threads are alive while we look
    worker = MeasurementProcess(paced, {"rig": str(clip["rig"]), "reference_length_mm": 40.0}, str(clip["rig"]),
                                stereo=True, live=False, fps=30.0, compute=ComputeSched("idle", cpus))
    try:
        worker.wait_ready(timeout_s=240)
        it = iter(worker)
        next(it)  # the worker is iterating its source: its decode-ahead thread runs
        pid = worker._proc.pid  # noqa: SLF001
        got = {int(t): thread_sched(int(t)) for t in os.listdir(f"/proc/{pid}/task")}
        rest = list(it)
    finally:
        worker.close()
    assert len(got) >= 2  # the measuring thread and the decoder at least
    assert all(s["cpus"] == cpus and s["policy"] == "idle" for s in got.values()), got
    assert [f.index for f in rest] == list(range(1, 12))  # and it measured every frame
    assert thread_sched(0) == me
