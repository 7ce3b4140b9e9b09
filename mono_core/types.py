"""Names shared by every package and the command line: the status vocabulary, the typed expected failure
(:class:`Failure`) and the sub-pixel estimators.

A light module (standard library only): the command line builds its parsers from it without importing numpy,
numba or the tracker. Where the project's shared types live (``docs/architecture.md``, "Shared types"): this
module and :mod:`mono_core.errors` (the exceptions), both in ``mono_core`` because every other package
(``calib``, ``stereo``, ``service``) already depends on it; neither imports anything of the project.
"""

from __future__ import annotations

from typing import Literal, NamedTuple, get_args

__all__ = ["STATUSES", "SUBPIXEL_METHODS", "Failure", "Status", "SubpixelMethod"]

#: Status of a measurement (a frame's record, an observation, a stereo measurement), with its ``reason``:
#: ``ok`` (a strain is given), ``tare`` (collecting reference frames), ``lost`` (suture or markers not found, or
#: no valid reference), ``slack`` (the suture is not straight), ``one_view`` (stereo: seen in one view only),
#: ``mismatch`` (stereo: the views disagree), ``error`` (the frame itself is unusable). ``docs/conventions.md``.
Status = Literal["ok", "tare", "lost", "slack", "one_view", "mismatch", "error"]

#: Every :data:`Status`, for run-time checks (``service.schema`` validates records against the same set).
STATUSES: frozenset[str] = frozenset(get_args(Status))



class Failure(NamedTuple):
    """An expected failure of an internal step, as a value (never an exception): the :data:`Status` it gives the
    frame and the ``reason``, a sentence naming what was measured against which bound ("correlation 0.41 <
    0.6"). A step returns ``Result | Failure``; the caller tests ``isinstance(got, Failure)``.

    It replaces the bare ``str`` reasons some steps still return (``docs/architecture.md``, "Shared types", lists
    them). ``str(failure)`` is the reason, so code that formats a reason reads either. A ``NamedTuple`` rather than
    a dataclass: this module stays light (the command line imports it; ``dataclasses`` imports ``inspect``).
    """

    status: Status
    reason: str

    def __str__(self) -> str:
        return self.reason

    def prefixed(self, context: str) -> Failure:
        """The same failure with ``context`` before its reason (``"left view: " + reason``)."""
        return Failure(self.status, f"{context}{self.reason}")


#: Sub-pixel marker estimator of ``mono_core.tracker.TrackerConfig.subpixel`` (``measure --subpixel``).
SubpixelMethod = Literal["fit", "centroid", "quadratic5"]

#: Every :data:`SubpixelMethod`, in the order the command line lists them (the first is the default).
SUBPIXEL_METHODS: tuple[str, ...] = get_args(SubpixelMethod)
