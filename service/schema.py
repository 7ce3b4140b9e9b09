"""The versioned per-frame record ``suture_strain/v2`` (reads ``suture_strain/v1`` too).

One record per processed frame: a JSONL line of ``suture-strain measure`` and the payload of the Zenoh
``.../strain`` topic. Fields are listed in ``docs/architecture.md``; frames, units and the status
vocabulary in ``docs/conventions.md``. Strain values are dimensionless fractions (0.002 = 0.2 %).

Validation rules (enforced by :class:`StrainRecord` on construction, hence also by
:meth:`StrainRecord.from_dict`):

- ``schema`` is ``"suture_strain/v2"`` (written) or ``"suture_strain/v1"`` (read: a v1 record has none of the
  fields new in v2);
- ``frame`` is an ``int >= 0`` (0-based index in the source), ``t_s`` a finite number;
- ``status`` is one of :data:`STATUSES`, ``reason`` a string;
- ``strain``, ``strain_sigma`` and ``segment_strains`` are ``null`` unless ``status == "ok"``, and
  ``strain`` is a finite number when it is ``"ok"`` (a trustworthy value or none at all);
- every number is finite (JSON has no NaN); lengths are > 0, sigmas and residuals >= 0;
- ``markers_mm`` is a list of ``[x, y, z]`` (mm, left camera frame), ``markers_px*`` lists of ``[x, y]``
  (px, each view's own coordinates), all ordered along the suture;
- ``seq``, ``t_capture_ns``, ``t_publish_ns`` (added by the Zenoh publisher) are ints >= 0;
- ``received`` (added by a subscriber, e.g. ``suture-strain listen --format json``: where and when the
  sample was received) is an object with ``key`` (the Zenoh key, a non-empty string), ``t_receive_ns``
  (wall clock, an int >= 0) and optionally ``rig_id`` (a string or null), nothing else;
- ``chord_mm`` > 0, ``curvature_max_per_mm`` >= 0, ``centreline_mm`` a list of ``[x, y, z]`` (mm) (v2);
- unknown fields are rejected (a new field means a new schema version).

Versions. ``suture_strain/v2`` (issue 11, curved sutures) adds ``chord_mm`` (the 3D distance between the
outermost markers), ``curvature_max_per_mm`` (the largest curvature of the thread over the span, 1/mm; null on
the straight line model) and ``centreline_mm`` (a few samples of the 3D curve, left camera frame; null unless
curved), and ``length_mm`` becomes the ARC length between the outermost markers along the thread (the chord in
v1; the same number for a straight thread, the line model). A v1 reader (which accepts exactly
``suture_strain/v1``) is told clearly: ``record field 'schema': expected 'suture_strain/v1', got
'suture_strain/v2'``; this module reads both (:data:`READABLE`).

Every violation raises :class:`mono_core.errors.InputError` naming the field and the bad value.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mono_core.errors import InputError

SCHEMA = "suture_strain/v2"
#: Schemas :meth:`StrainRecord.from_dict` accepts (the fields new in v2 must be absent or null in a v1 record).
READABLE = ("suture_strain/v1", "suture_strain/v2")
#: Fields added by ``suture_strain/v2``.
V2_FIELDS = ("chord_mm", "curvature_max_per_mm", "centreline_mm")

#: Per-frame status vocabulary (docs/conventions.md).
STATUSES = frozenset({"ok", "tare", "lost", "slack", "one_view", "mismatch", "error"})

__all__ = ["SCHEMA", "READABLE", "STATUSES", "StrainRecord", "V2_FIELDS"]

_FLOAT_FIELDS = (
    "strain",
    "strain_sigma",
    "length_mm",
    "reference_length_mm",
    "angle_deg",
    "visible_strain",
    "visible_strain_left",
    "visible_strain_right",
    "residual_px",
    "chord_mm",
    "curvature_max_per_mm",
)
_POSITIVE = frozenset({"length_mm", "reference_length_mm", "chord_mm"})
_NON_NEGATIVE = frozenset({"strain_sigma", "residual_px", "curvature_max_per_mm"})
_POINT_FIELDS = {"markers_mm": 3, "markers_px": 2, "markers_px_left": 2, "markers_px_right": 2, "centreline_mm": 3}
_OK_ONLY = ("strain", "strain_sigma", "segment_strains")
_ZENOH_INT_FIELDS = ("seq", "t_capture_ns", "t_publish_ns")
_RECEIVED_KEYS = frozenset({"key", "rig_id", "t_receive_ns"})


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_number(value: Any) -> bool:
    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, (bool, np.bool_)))


def _float(name: str, value: Any) -> float:
    if not _is_number(value):
        raise InputError(f"record field {name!r}: expected a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise InputError(f"record field {name!r}: expected a finite number, got {value!r}")
    return out


def _received(value: Any) -> dict[str, Any]:
    """Validate the ``received`` field (see the module docstring); a plain dict."""
    if not isinstance(value, Mapping):
        raise InputError(f"record field 'received': expected an object, got {value!r}")
    unknown = sorted(set(value) - _RECEIVED_KEYS)
    if unknown:
        raise InputError(f"record field 'received.{unknown[0]}': unknown in schema {SCHEMA}")
    key = value.get("key")
    if not isinstance(key, str) or not key:
        raise InputError(f"record field 'received.key': expected a non-empty string, got {key!r}")
    t_ns = value.get("t_receive_ns")
    if not _is_int(t_ns) or t_ns < 0:
        raise InputError(f"record field 'received.t_receive_ns': expected an int >= 0, got {t_ns!r}")
    rig_id = value.get("rig_id")
    if rig_id is not None and not isinstance(rig_id, str):
        raise InputError(f"record field 'received.rig_id': expected a string or null, got {rig_id!r}")
    return {"key": key, "rig_id": rig_id, "t_receive_ns": int(t_ns)}


def _points(name: str, value: Any, dim: int) -> tuple[tuple[float, ...], ...]:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise InputError(f"record field {name!r}: expected a list of [{'x, y, z' if dim == 3 else 'x, y'}], "
                         f"got {value!r}")
    out = []
    for i, p in enumerate(value):
        if isinstance(p, np.ndarray):
            p = p.tolist()
        if isinstance(p, (str, bytes)) or not isinstance(p, Sequence) or len(p) != dim:
            raise InputError(f"record field {name!r}[{i}]: expected {dim} numbers, got {p!r}")
        out.append(tuple(_float(f"{name}[{i}]", c) for c in p))
    return tuple(out)


@dataclass(frozen=True)
class StrainRecord:
    """One frame's measurement, schema ``suture_strain/v2`` (module docstring: versions).

    Construct with keyword arguments; numpy scalars and arrays are accepted and normalised to plain
    Python floats and tuples. Optional fields default to ``None`` (``null`` in JSON).

    Attributes
    ----------
    frame : int
        0-based index of the frame in the source.
    t_s : float
        Time of the frame in the source (s).
    status : str
        One of :data:`STATUSES`.
    reason : str
        Human-readable explanation of the status ("" when ``ok``).
    strain : float or None
        Total strain (stereo) or visible strain (mono), a fraction; ``None`` unless ``status == "ok"``.
    strain_sigma : float or None
        1-sigma uncertainty of ``strain`` (fraction).
    segment_strains : tuple of (float or None) or None
        Strain of each segment between consecutive markers (fraction).
    length_mm, reference_length_mm : float or None
        Current and reference length between the tracked markers (mm): the ARC length along the thread (v2; a
        straight thread's chord; v1: always the chord). Mono mode: ``length_mm`` is
        null and ``reference_length_mm`` is the given ``--reference-length-mm`` (converted to px with the
        working distance) or null (a px reference from tare frames, reported only through ``visible_strain``).
    angle_deg : float or None
        Angle between the suture and the left image plane (degrees).
    markers_mm : tuple of (x, y, z) or None
        Marker positions in the left camera frame (mm), ordered along the suture.
    markers_px, markers_px_left, markers_px_right : tuple of (x, y) or None
        Marker centres (px) in the mono view / each stereo view's own coordinates.
    visible_strain, visible_strain_left, visible_strain_right : float or None
        The in-image strain a single camera sees (the seed paper's measurement; fraction).
    residual_px : float or None
        RMS reprojection residual of the triangulated markers (px).
    chord_mm : float or None
        3D distance between the outermost markers (mm); v2.
    curvature_max_per_mm : float or None
        Largest curvature of the thread over the span (1/mm); null on the straight line model; v2.
    centreline_mm : tuple of (x, y, z) or None
        Samples of the curved thread's 3D centreline (left camera frame, mm); null unless curved; v2.
    seq, t_capture_ns, t_publish_ns : int or None
        Added by the Zenoh publisher only (sequence number, capture and publish wall-clock times in ns).
    received : dict or None
        Added by a subscriber only: ``{"key": str, "rig_id": str | None, "t_receive_ns": int}``.
    """

    frame: int
    t_s: float
    status: str
    reason: str = ""
    strain: float | None = None
    strain_sigma: float | None = None
    segment_strains: tuple[float | None, ...] | None = None
    length_mm: float | None = None
    reference_length_mm: float | None = None
    angle_deg: float | None = None
    markers_mm: tuple[tuple[float, float, float], ...] | None = None
    markers_px: tuple[tuple[float, float], ...] | None = None
    markers_px_left: tuple[tuple[float, float], ...] | None = None
    markers_px_right: tuple[tuple[float, float], ...] | None = None
    visible_strain: float | None = None
    visible_strain_left: float | None = None
    visible_strain_right: float | None = None
    residual_px: float | None = None
    chord_mm: float | None = None
    curvature_max_per_mm: float | None = None
    centreline_mm: tuple[tuple[float, float, float], ...] | None = None
    seq: int | None = None
    t_capture_ns: int | None = None
    t_publish_ns: int | None = None
    received: Mapping[str, Any] | None = None
    schema: str = SCHEMA

    def __post_init__(self) -> None:
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen)
        if self.schema not in READABLE:
            raise InputError(f"record field 'schema': expected {SCHEMA!r} (or {READABLE[0]!r}), got {self.schema!r}")
        if self.schema != SCHEMA:
            for name in V2_FIELDS:
                if getattr(self, name) is not None:
                    raise InputError(f"record field {name!r}: not in schema {self.schema} (new in {SCHEMA})")
        if not _is_int(self.frame) or self.frame < 0:
            raise InputError(f"record field 'frame': expected an int >= 0, got {self.frame!r}")
        set_("frame", int(self.frame))
        set_("t_s", _float("t_s", self.t_s))
        if not isinstance(self.status, str) or self.status not in STATUSES:
            raise InputError(f"record field 'status': expected one of {sorted(STATUSES)}, got {self.status!r}")
        if not isinstance(self.reason, str):
            raise InputError(f"record field 'reason': expected a string, got {self.reason!r}")
        for name in _FLOAT_FIELDS:
            value = getattr(self, name)
            if value is None:
                continue
            value = _float(name, value)
            if name in _POSITIVE and value <= 0:
                raise InputError(f"record field {name!r}: expected > 0, got {value!r}")
            if name in _NON_NEGATIVE and value < 0:
                raise InputError(f"record field {name!r}: expected >= 0, got {value!r}")
            set_(name, value)
        if self.segment_strains is not None:
            seg = self.segment_strains
            if isinstance(seg, np.ndarray):
                seg = seg.tolist()
            if isinstance(seg, (str, bytes)) or not isinstance(seg, Sequence):
                raise InputError(f"record field 'segment_strains': expected a list, got {seg!r}")
            set_("segment_strains", tuple(None if s is None else _float(f"segment_strains[{i}]", s)
                                          for i, s in enumerate(seg)))
        for name, dim in _POINT_FIELDS.items():
            value = getattr(self, name)
            if value is not None:
                set_(name, _points(name, value, dim))
        for name in _ZENOH_INT_FIELDS:
            value = getattr(self, name)
            if value is not None:
                if not _is_int(value) or value < 0:
                    raise InputError(f"record field {name!r}: expected an int >= 0, got {value!r}")
                set_(name, int(value))
        if self.received is not None:
            set_("received", _received(self.received))
        if self.status == "ok":
            if self.strain is None:
                raise InputError("record field 'strain': status is 'ok' but strain is null")
        else:
            for name in _OK_ONLY:
                if getattr(self, name) is not None:
                    raise InputError(f"record field {name!r}: must be null when status is "
                                     f"{self.status!r}, got {getattr(self, name)!r}")

    # ------------------------------------------------------------------ conversions
    def to_dict(self) -> dict[str, Any]:
        """The record as a JSON-ready dict (lists, floats, ``None``).

        The Zenoh-only fields (``seq``, ``t_capture_ns``, ``t_publish_ns``, ``received``) appear only when set.
        """
        out: dict[str, Any] = {"schema": self.schema}
        for f in dataclasses.fields(self):
            if f.name == "schema":
                continue
            value = getattr(self, f.name)
            if (f.name in _ZENOH_INT_FIELDS or f.name == "received") and value is None:
                continue
            if f.name in V2_FIELDS and self.schema != SCHEMA:  # a v1 record stays v1
                continue
            if f.name == "received":
                value = dict(value)
            if f.name in _POINT_FIELDS and value is not None:
                value = [list(p) for p in value]
            elif f.name == "segment_strains" and value is not None:
                value = list(value)
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> StrainRecord:
        """Validate and build a record from a decoded JSON object.

        Raises
        ------
        InputError
            When a field is missing, unknown, of the wrong type or violates the rules of the module
            docstring; the message names the field.
        """
        if not isinstance(data, Mapping):
            raise InputError(f"record: expected a JSON object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise InputError(f"record field {unknown[0]!r}: unknown in schema {data.get('schema', SCHEMA)}")
        for required in ("schema", "frame", "t_s", "status"):
            if required not in data:
                raise InputError(f"record field {required!r}: missing")
        return cls(**dict(data))

    def to_json(self) -> str:
        """One compact JSON line (no trailing newline; NaN is impossible by construction)."""
        return json.dumps(self.to_dict(), separators=(",", ":"), allow_nan=False)

    @classmethod
    def from_json(cls, text: str | bytes) -> StrainRecord:
        """Parse one JSON line; raises :class:`InputError` for invalid JSON or an invalid record."""
        try:
            data = json.loads(text)
        except (ValueError, TypeError) as exc:
            raise InputError(f"record: not valid JSON ({exc})") from None
        return cls.from_dict(data)

    def replace(self, **changes: Any) -> StrainRecord:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)
