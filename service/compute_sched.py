"""CPU priority and CPU affinity of ``serve``'s compute threads (the measurement worker), Linux.

Why (``docs/zenoh.md``, *Delivery: the compute threads' priority and CPUs*): on a 2-core machine the decoder and
the measurement keep the CPUs busy, so that the Zenoh I/O thread woken by a put (and a local subscriber's) waits
for the running thread's slice to end (a 4 ms tick at HZ 250) before it runs. Lowering the compute threads'
scheduling class, or keeping them off one CPU, lets the woken threads run at once.

Everything here acts on threads by their kernel thread id (``threading.get_native_id()``, ``/proc/self/task``): on
Linux ``sched_setaffinity``, ``sched_setscheduler`` and ``setpriority(PRIO_PROCESS, tid)`` change that thread
only, and a thread created later inherits the creating thread's settings. An unprivileged process may lower its
own threads' priority (raise their nice value, ``SCHED_BATCH``, ``SCHED_IDLE``) and restrict them to CPUs it is
allowed to use.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from mono_core.errors import InputError

log = logging.getLogger(__name__)

#: ``--compute-priority`` values: ``normal`` (unchanged), ``nice`` (+:data:`COMPUTE_NICE`), ``batch``
#: (``SCHED_BATCH``), ``idle`` (``SCHED_IDLE``).
COMPUTE_PRIORITIES = ("normal", "nice", "batch", "idle")
#: Nice increment of the ``nice`` compute priority.
COMPUTE_NICE = 10


@dataclass(frozen=True)
class ComputeSched:
    """What to apply to the compute threads.

    Attributes
    ----------
    priority : str
        One of :data:`COMPUTE_PRIORITIES`.
    cpus : frozenset of int or None
        The CPUs the compute threads may run on; ``None``: unchanged (all the process may use).
    """

    priority: str = "normal"
    cpus: frozenset[int] | None = None

    def describe(self) -> str:
        cpus = "all CPUs" if self.cpus is None else f"CPUs {format_cpu_list(self.cpus)}"
        return f"priority {self.priority}, {cpus}"


def format_cpu_list(cpus: Iterable[int]) -> str:
    """``{0, 1, 2, 5}`` -> ``"0-2,5"``."""
    out, run = [], []
    for c in sorted(set(cpus)):
        if run and c == run[-1] + 1:
            run.append(c)
            continue
        if run:
            out.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
        run = [c]
    if run:
        out.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
    return ",".join(out)


def available_cpus() -> frozenset[int]:
    """The CPUs this process may run on (``os.sched_getaffinity``; all of ``os.cpu_count()`` elsewhere)."""
    if hasattr(os, "sched_getaffinity"):
        return frozenset(os.sched_getaffinity(0))
    return frozenset(range(os.cpu_count() or 1))


def parse_cpu_list(text: str, *, available: frozenset[int] | None = None, option: str = "--compute-cpus",
                   auto: frozenset[int] | None = None) -> frozenset[int] | None:
    """The CPUs of a ``--compute-cpus`` (or ``--service-cpus``) value.

    ``all``: ``None`` (no restriction). ``auto``: ``auto`` if given, else (``--compute-cpus``) with 2 or more
    available CPUs all but the lowest-numbered one (left to the service's own threads: the frame loop, Zenoh's I/O
    threads), else ``None``. Otherwise a list such as ``1``, ``1-3`` or ``0,2-3``, every CPU of which the process
    must be allowed to use.

    Raises
    ------
    InputError
        Not a CPU list, an empty one, or CPUs the process may not use (they are named, with the available ones).
    """
    avail = available_cpus() if available is None else frozenset(available)
    text = text.strip()
    if text == "all":
        return None
    if text == "auto":
        if auto is not None:
            return frozenset(auto)
        return frozenset(sorted(avail)[1:]) if len(avail) >= 2 else None
    cpus: set[int] = set()
    for part in text.split(","):
        lo, dash, hi = part.strip().partition("-")
        try:
            a, b = int(lo), int(hi) if dash else int(lo)
        except ValueError:
            raise InputError(f"{option}: {text!r} is not a CPU list (e.g. 1, 1-3, 0,2-3, auto, all)") from None
        if a < 0 or b < a:
            raise InputError(f"{option}: {part.strip()!r} in {text!r} is not a CPU range (lowest first, >= 0)")
        cpus.update(range(a, b + 1))
    missing = cpus - avail
    if missing:
        raise InputError(f"{option}: CPU {format_cpu_list(missing)} not available to this process "
                         f"(available: {format_cpu_list(avail)})")
    return frozenset(cpus)


def resolve_cpus(compute_text: str, service_text: str, *, available: frozenset[int] | None = None
                 ) -> tuple[frozenset[int] | None, frozenset[int] | None]:
    """The CPUs of the measurement worker and of the service's own threads (``--compute-cpus``, ``--service-cpus``).

    The worker's are a concrete set (``all``: every available CPU), since it would otherwise inherit the
    service's. The service's ``auto``: the available CPUs the worker does not use (``None``, unchanged, when it
    uses them all). Without CPU affinity (not Linux) ``auto`` and ``all`` change nothing (``None, None``).

    Returns
    -------
    (frozenset of int or None, frozenset of int or None)
        The worker's CPUs, the service's (``None``: unchanged).

    Raises
    ------
    InputError
        An invalid list (:func:`parse_cpu_list`), or a list where CPU affinity is not supported.
    """
    if available is None and not hasattr(os, "sched_setaffinity"):
        if {compute_text.strip(), service_text.strip()} <= {"auto", "all"}:
            return None, None
        raise InputError("--compute-cpus / --service-cpus: CPU lists need CPU affinity (Linux); use auto or all")
    avail = available_cpus() if available is None else frozenset(available)
    compute = parse_cpu_list(compute_text, available=avail) or avail
    rest = avail - compute
    service = parse_cpu_list(service_text, available=avail, option="--service-cpus", auto=rest or avail)
    return compute, (None if service == avail else service)


def parse_priority(text: str) -> str:
    """A ``--compute-priority`` value (one of :data:`COMPUTE_PRIORITIES`)."""
    if text not in COMPUTE_PRIORITIES:
        raise InputError(f"--compute-priority: expected one of {', '.join(COMPUTE_PRIORITIES)}, got {text!r}")
    return text


def thread_ids() -> list[int]:
    """The kernel ids of this process's threads (``/proc/self/task``; the calling thread's elsewhere)."""
    task = Path("/proc/self/task")
    if task.is_dir():
        return sorted(int(p.name) for p in task.iterdir() if p.name.isdigit())
    return [threading.get_native_id()]


def apply_to_thread(tid: int, sched: ComputeSched) -> str | None:
    """Apply ``sched`` to the thread ``tid`` of this process.

    Returns
    -------
    str or None
        ``None`` when done; otherwise why not (not Linux, not permitted, the thread ended).
    """
    try:
        if sched.cpus is not None:
            if not hasattr(os, "sched_setaffinity"):
                return "CPU affinity is Linux-only"
            os.sched_setaffinity(tid, sched.cpus)
        if sched.priority == "normal":
            return None
        if not hasattr(os, "SCHED_IDLE"):
            return "thread scheduling policies are Linux-only"
        if sched.priority == "idle":
            os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
        elif sched.priority == "batch":
            os.sched_setscheduler(tid, os.SCHED_BATCH, os.sched_param(0))
        else:  # nice: relative to the thread's current value, at most 19
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + COMPUTE_NICE))
    except OSError as exc:  # ProcessLookupError: the thread ended meanwhile; PermissionError in a container
        return f"{type(exc).__name__}: {exc}"
    return None


def apply_to_process(sched: ComputeSched) -> list[str]:
    """Apply ``sched`` to every thread of this process (threads created later inherit it from their creator).

    Returns
    -------
    list of str
        One ``"thread TID: why"`` per thread it could not be applied to (empty when all were done).
    """
    problems = []
    for tid in thread_ids():
        why = apply_to_thread(tid, sched)
        if why and not why.startswith("ProcessLookupError"):  # a thread that ended has nothing to set
            problems.append(f"thread {tid}: {why}")
    return problems


def thread_sched(tid: int) -> dict[str, object]:
    """The policy name, nice value and CPUs of thread ``tid`` of this process (Linux; for tests and logs)."""
    names = {os.SCHED_OTHER: "normal", os.SCHED_BATCH: "batch", os.SCHED_IDLE: "idle"}
    policy = os.sched_getscheduler(tid)
    return {"policy": names.get(policy, str(policy)), "nice": os.getpriority(os.PRIO_PROCESS, tid),
            "cpus": frozenset(os.sched_getaffinity(tid))}
