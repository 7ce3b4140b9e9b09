"""Round trips and invalid samples for the suture_strain/v2 record (and v1 records read)."""

import json

import numpy as np
import pytest

from mono_core.errors import InputError, SutureStrainError
from service.schema import READABLE, SCHEMA, STATUSES, V2_FIELDS, StrainRecord


def _stereo_ok(rng):
    markers_mm = rng.normal(size=(5, 3)) + [0.0, 0.0, 60.0]
    return StrainRecord(
        frame=np.int64(12), t_s=np.float64(0.4), status="ok", reason="",
        strain=np.float64(0.0031), strain_sigma=0.0002, segment_strains=np.array([0.003, 0.0032, 0.0031, 0.003]),
        length_mm=20.06, reference_length_mm=20.0, angle_deg=33.0,
        markers_mm=markers_mm, markers_px_left=rng.uniform(0, 1000, (5, 2)),
        markers_px_right=rng.uniform(0, 1000, (5, 2)),
        visible_strain_left=-0.12, visible_strain_right=-0.11, residual_px=0.04,
    )


def test_round_trip_stereo_dict_and_json():
    rec = _stereo_ok(np.random.default_rng(1))
    d = rec.to_dict()
    assert d["schema"] == SCHEMA
    assert isinstance(d["frame"], int) and isinstance(d["strain"], float)
    assert isinstance(d["markers_mm"], list) and len(d["markers_mm"][0]) == 3
    assert "seq" not in d  # Zenoh-only fields appear only when set
    assert StrainRecord.from_dict(d) == rec
    line = rec.to_json()
    assert "\n" not in line
    assert StrainRecord.from_json(line) == rec
    assert json.loads(line) == d


def test_round_trip_mono_non_ok_and_zenoh_fields():
    rec = StrainRecord(frame=0, t_s=0.0, status="tare", reason="collecting reference 1/10",
                       markers_px=[[10.5, 20.25], [30.0, 40.0]], visible_strain=None,
                       seq=7, t_capture_ns=1_700_000_000_000_000_000, t_publish_ns=1_700_000_000_000_100_000)
    d = rec.to_dict()
    assert d["strain"] is None and d["seq"] == 7
    assert StrainRecord.from_json(rec.to_json()) == rec


@pytest.mark.parametrize("status", sorted(STATUSES - {"ok"}))
def test_every_non_ok_status_round_trips_with_null_strain(status):
    rec = StrainRecord(frame=3, t_s=0.1, status=status, reason="why")
    assert StrainRecord.from_dict(rec.to_dict()).status == status


def _valid():
    return _stereo_ok(np.random.default_rng(2)).to_dict()


@pytest.mark.parametrize(("field", "value", "match"), [
    ("schema", "suture_strain/v0", "'schema'"),
    ("frame", -1, "'frame'"),
    ("frame", 1.5, "'frame'"),
    ("frame", True, "'frame'"),
    ("t_s", "0.1", "'t_s'"),
    ("t_s", float("nan"), "'t_s'"),
    ("status", "ended", "'status'"),
    ("status", "OK", "'status'"),
    ("reason", None, "'reason'"),
    ("strain", None, "'strain'"),        # ok without a strain
    ("strain", float("inf"), "'strain'"),
    ("strain", "0.1", "'strain'"),
    ("strain_sigma", -0.001, "'strain_sigma'"),
    ("length_mm", 0.0, "'length_mm'"),
    ("reference_length_mm", -3.0, "'reference_length_mm'"),
    ("residual_px", -0.1, "'residual_px'"),
    ("markers_mm", [[1.0, 2.0]], r"'markers_mm'\[0\]"),
    ("markers_mm", "abc", "'markers_mm'"),
    ("markers_px_left", [[1.0, float("nan")]], r"'markers_px_left\[0\]'"),
    ("segment_strains", 0.1, "'segment_strains'"),
    ("seq", -2, "'seq'"),
    ("chord_mm", 0.0, "'chord_mm'"),
    ("chord_mm", float("nan"), "'chord_mm'"),
    ("curvature_max_per_mm", -0.01, "'curvature_max_per_mm'"),
    ("centreline_mm", [[1.0, 2.0]], r"'centreline_mm'\[0\]"),
    ("schema", "suture_strain/v3", "'schema'.*v2"),
])
def test_invalid_field_is_named(field, value, match):
    d = _valid()
    d[field] = value
    with pytest.raises(InputError, match=match):
        StrainRecord.from_dict(d)


@pytest.mark.parametrize("field", ["strain", "strain_sigma", "segment_strains"])
def test_strain_fields_must_be_null_unless_ok(field):
    d = _valid()
    d["status"] = "lost"
    for f in ("strain", "strain_sigma", "segment_strains"):
        if f != field:
            d[f] = None
    with pytest.raises(InputError, match=f"'{field}'.*'lost'"):
        StrainRecord.from_dict(d)


@pytest.mark.parametrize("field", ["schema", "frame", "t_s", "status"])
def test_missing_required_field(field):
    d = _valid()
    del d[field]
    with pytest.raises(InputError, match=f"'{field}': missing"):
        StrainRecord.from_dict(d)


def test_unknown_field_and_non_object():
    d = _valid()
    d["strain_percent"] = 0.3
    with pytest.raises(InputError, match="'strain_percent'"):
        StrainRecord.from_dict(d)
    with pytest.raises(InputError, match="JSON object"):
        StrainRecord.from_dict([1, 2])
    with pytest.raises(InputError, match="not valid JSON"):
        StrainRecord.from_json("{not json")
    with pytest.raises(SutureStrainError, match="'t_s'"):
        StrainRecord.from_json('{"schema": "suture_strain/v1", "frame": 0, "t_s": NaN, "status": "lost"}')


def test_record_is_frozen_and_replace_revalidates():
    rec = StrainRecord(frame=0, t_s=0.0, status="lost", reason="no line")
    with pytest.raises(AttributeError):
        rec.status = "ok"  # type: ignore[misc]
    with pytest.raises(InputError, match="'strain'"):
        rec.replace(status="ok")
    assert rec.replace(status="ok", strain=0.001, reason="").strain == pytest.approx(0.001)


def test_v2_curved_fields_round_trip():
    """A curved suture's record: the arc length, the chord, the curvature and a few 3D centreline samples."""
    rng = np.random.default_rng(3)
    rec = _stereo_ok(rng).replace(length_mm=40.27, chord_mm=40.21, curvature_max_per_mm=0.0047,
                                  centreline_mm=rng.normal(size=(9, 3)) + [0.0, 0.0, 60.0])
    assert SCHEMA == "suture_strain/v2" and rec.schema == SCHEMA
    d = rec.to_dict()
    assert d["chord_mm"] == 40.21 and len(d["centreline_mm"]) == 9 and len(d["centreline_mm"][0]) == 3
    assert StrainRecord.from_json(rec.to_json()) == rec
    straight = _stereo_ok(rng).to_dict()
    assert straight["chord_mm"] is None and straight["curvature_max_per_mm"] is None  # written as null


def test_v1_records_are_read_and_stay_v1():
    """A v1 record (written before the curved-suture fields) is read as it is and written back as v1; a v1 record
    holding a v2 field is refused, naming it."""
    v1 = {"schema": READABLE[0], "frame": 3, "t_s": 0.1, "status": "ok", "reason": "", "strain": 0.002,
          "strain_sigma": 0.0001, "length_mm": 40.1}
    rec = StrainRecord.from_dict(v1)
    assert rec.schema == "suture_strain/v1" and rec.chord_mm is None
    out = rec.to_dict()
    assert out["schema"] == "suture_strain/v1" and not set(V2_FIELDS) & set(out)
    for name, value in (("chord_mm", 40.0), ("curvature_max_per_mm", 0.01), ("centreline_mm", [[0, 0, 60]])):
        with pytest.raises(InputError, match=f"'{name}'.*not in schema suture_strain/v1"):
            StrainRecord.from_dict({**v1, name: value})


def test_a_v1_reader_is_told_clearly():
    """What a reader that accepts exactly v1 (the previous version of this module) says about a v2 record."""
    d = _stereo_ok(np.random.default_rng(4)).to_dict()
    assert d["schema"] != READABLE[0]  # the check such a reader makes first: "expected 'suture_strain/v1'"
