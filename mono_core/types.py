"""Names shared by every package and the command line: the status vocabulary and the sub-pixel estimators.

A light module (standard library only): the command line builds its parsers from it without importing numpy,
numba or the tracker. Where the project's shared types live (``docs/architecture.md``, "Shared types"): this
module and :mod:`mono_core.errors` (the exceptions), both in ``mono_core`` because every other package
(``calib``, ``stereo``, ``service``) already depends on it; neither imports anything of the project.
"""

from __future__ import annotations

from typing import Literal, get_args

__all__ = ["STATUSES", "SUBPIXEL_METHODS", "Status", "SubpixelMethod"]

#: Status of a measurement (a frame's record, an observation, a stereo measurement), with its ``reason``:
#: ``ok`` (a strain is given), ``tare`` (collecting reference frames), ``lost`` (suture or markers not found, or
#: no valid reference), ``slack`` (the suture is not straight), ``one_view`` (stereo: seen in one view only),
#: ``mismatch`` (stereo: the views disagree), ``error`` (the frame itself is unusable). ``docs/conventions.md``.
Status = Literal["ok", "tare", "lost", "slack", "one_view", "mismatch", "error"]

#: Every :data:`Status`, for run-time checks (``service.schema`` validates records against the same set).
STATUSES: frozenset[str] = frozenset(get_args(Status))

#: Sub-pixel marker estimator of ``mono_core.tracker.TrackerConfig.subpixel`` (``measure --subpixel``).
SubpixelMethod = Literal["fit", "centroid", "quadratic5"]

#: Every :data:`SubpixelMethod`, in the order the command line lists them (the first is the default).
SUBPIXEL_METHODS: tuple[str, ...] = get_args(SubpixelMethod)
