"""``serve --compute-priority`` / ``--compute-cpus``: CPU lists, their errors, and what a thread gets.

The settings are applied to a helper thread of the test process (never to the test process's own threads: a
raised nice value cannot be lowered again without privilege); the measurement worker's threads are checked in
``test_serve_worker.py``.
"""

from __future__ import annotations

import os
import threading

import pytest

from mono_core.errors import InputError
from service.cli import main
from service.compute_sched import (
    COMPUTE_NICE,
    ComputeSched,
    apply_to_thread,
    available_cpus,
    format_cpu_list,
    parse_cpu_list,
    resolve_cpus,
    thread_sched,
)

linux_only = pytest.mark.skipif(not hasattr(os, "SCHED_IDLE") or not hasattr(os, "sched_setaffinity"),
                                reason="thread scheduling policies and affinity are Linux-only")


@pytest.mark.parametrize(("text", "available", "expected"), [
    ("1", {0, 1}, {1}),
    ("0-2,5", {0, 1, 2, 3, 4, 5}, {0, 1, 2, 5}),
    (" 2 , 0 ", {0, 1, 2}, {0, 2}),
    ("auto", {0, 1}, {1}),                # one CPU left to Zenoh's I/O threads and the subscribers
    ("auto", {2, 5, 7}, {5, 7}),          # the lowest-numbered one of those allowed, not CPU 0
    ("auto", {3}, None),                  # a single CPU: nothing to leave free
    ("all", {0, 1}, None),
])
def test_cpu_lists(text, available, expected):
    got = parse_cpu_list(text, available=frozenset(available))
    assert got == (None if expected is None else frozenset(expected))


@pytest.mark.parametrize(("text", "match"), [
    ("4", r"CPU 4 not available to this process \(available: 0-1\)"),
    ("1-5", r"CPU 2-5 not available to this process \(available: 0-1\)"),
    ("one", r"'one' is not a CPU list"),
    ("1,", r"'1,' is not a CPU list"),
    ("", r"'' is not a CPU list"),
    ("3-1", r"'3-1' in '3-1' is not a CPU range"),
    ("-1", r"'-1' is not a CPU list"),
])
def test_an_invalid_cpu_list_is_a_clear_error(text, match):
    with pytest.raises(InputError, match="--compute-cpus: " + match):
        parse_cpu_list(text, available=frozenset({0, 1}))


@pytest.mark.parametrize(("compute", "service", "available", "expected"), [
    ("auto", "auto", {0, 1}, ({1}, {0})),               # the default on 2 CPUs: the service on the free one
    ("auto", "auto", {0, 1, 2, 3}, ({1, 2, 3}, {0})),
    ("auto", "auto", {4}, ({4}, None)),                 # one CPU: nothing to split
    ("all", "auto", {0, 1}, ({0, 1}, None)),            # the worker everywhere: the service too (unchanged)
    ("all", "all", {0, 1}, ({0, 1}, None)),
    ("2-3", "auto", {0, 1, 2, 3}, ({2, 3}, {0, 1})),
    ("1", "all", {0, 1}, ({1}, None)),
    ("auto", "1", {0, 1, 2}, ({1, 2}, {1})),            # explicit lists may overlap
])
def test_the_worker_and_the_service_cpus(compute, service, available, expected):
    got = resolve_cpus(compute, service, available=frozenset(available))
    assert got == (frozenset(expected[0]), None if expected[1] is None else frozenset(expected[1]))


def test_an_invalid_service_cpu_list_names_its_option():
    with pytest.raises(InputError, match=r"--service-cpus: CPU 7 not available to this process \(available: 0-1\)"):
        resolve_cpus("auto", "7", available=frozenset({0, 1}))
    with pytest.raises(InputError, match=r"--compute-cpus: 'x' is not a CPU list"):
        resolve_cpus("x", "auto", available=frozenset({0, 1}))


def test_without_cpu_affinity_the_defaults_change_nothing_and_a_list_is_refused(monkeypatch):
    monkeypatch.delattr(os, "sched_setaffinity", raising=False)  # as on macOS / Windows
    assert resolve_cpus("auto", "auto") == (None, None)
    assert resolve_cpus("all", "auto") == (None, None)
    with pytest.raises(InputError, match="CPU lists need CPU affinity"):
        resolve_cpus("1", "auto")


def test_format_cpu_list_round_trips():
    for cpus in ({0}, {0, 1, 2, 5}, {1, 3, 4, 5, 9}):
        assert parse_cpu_list(format_cpu_list(cpus), available=frozenset(range(10))) == frozenset(cpus)


def _in_thread(sched: ComputeSched) -> tuple[str | None, dict[str, object]]:
    """Apply ``sched`` to a new thread (by its id, from another thread, as the worker does) and read it back."""
    started, done = threading.Event(), threading.Event()
    box: dict[str, object] = {}

    def target() -> None:
        box["tid"] = threading.get_native_id()
        started.set()
        done.wait(10)

    th = threading.Thread(target=target)
    th.start()
    started.wait(10)
    try:
        why = apply_to_thread(box["tid"], sched)
        return why, thread_sched(box["tid"])
    finally:
        done.set()
        th.join()


@linux_only
@pytest.mark.parametrize("priority", ["normal", "nice", "batch", "idle"])
def test_a_thread_gets_the_priority_and_cpus_asked_and_the_others_keep_theirs(priority):
    me = threading.get_native_id()
    before = thread_sched(me)
    cpus = frozenset({max(available_cpus())})
    why, got = _in_thread(ComputeSched(priority=priority, cpus=cpus))
    assert why is None
    assert got["cpus"] == cpus
    assert got["policy"] == {"normal": before["policy"], "nice": before["policy"], "batch": "batch",
                             "idle": "idle"}[priority]
    expected_nice = min(19, before["nice"] + COMPUTE_NICE) if priority == "nice" else before["nice"]
    assert got["nice"] == expected_nice
    assert thread_sched(me) == before  # only the thread asked for


def test_serve_refuses_an_invalid_cpu_list_before_opening_anything(capsys, tmp_path):
    bad = max(available_cpus()) + 1
    code = main(["serve", "--rig", str(tmp_path / "norig"), "--sbs", "x.avi", "--rig-id", "r1",
                 "--compute-cpus", str(bad)])
    err = capsys.readouterr().err
    assert code == 2 and f"--compute-cpus: CPU {bad} not available to this process" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("extra", [["--measure-in-process", "--compute-priority", "idle"],
                                   ["--measure-in-process", "--service-cpus", "0"],
                                   ["--preview-hz", "2", "--compute-cpus", "all"]])
def test_serve_refuses_compute_options_with_an_in_process_measurement(capsys, tmp_path, extra):
    code = main(["serve", "--rig", str(tmp_path / "norig"), "--sbs", "x.avi", "--rig-id", "r1", *extra])
    err = capsys.readouterr().err
    assert code == 2 and f"{extra[-2]}: only with the measurement worker, not with --measure-in-process" in err
