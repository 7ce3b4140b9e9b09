"""JSONL/CSV/plot/overlay writers."""

import csv
import errno
import json
import os
import re

import cv2
import numpy as np
import pytest

from mono_core.errors import InputError
from service.outputs import CSV_COLUMNS, JsonlWriter, OutputError, Outputs, check_output_paths
from service.schema import StrainRecord
from service.sources import Frame


def _records(n):
    rng = np.random.default_rng(5)
    for i in range(n):
        if i < 3:
            yield StrainRecord(frame=i, t_s=i / 30, status="tare", reason="collecting reference")
        elif i == 6:
            yield StrainRecord(frame=i, t_s=i / 30, status="lost", reason="no line")
        else:
            q = np.column_stack([np.linspace(100, 500, 5), 240 + rng.normal(0, 0.1, 5)])
            yield StrainRecord(frame=i, t_s=i / 30, status="ok", strain=0.001 * i, strain_sigma=0.0002,
                               markers_px=q, visible_strain=0.001 * i)


def test_jsonl_is_flushed_per_record_and_csv(tmp_path):
    out, cs = tmp_path / "o.jsonl", tmp_path / "o.csv"
    outs = Outputs(out=str(out), csv_path=str(cs))
    recs = list(_records(8))
    for k, r in enumerate(recs):
        outs.write(None, r)
        # readable from another handle before close: nothing is lost if the process dies now
        lines = out.read_text().splitlines()
        assert len(lines) == k + 1
        assert StrainRecord.from_json(lines[-1]) == r
    outs.close()
    with cs.open() as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0].keys()) == CSV_COLUMNS
    assert [int(r["frame"]) for r in rows] == list(range(8))
    assert rows[0]["strain"] == "" and float(rows[5]["strain"]) == pytest.approx(0.005)
    assert rows[5]["n_markers"] == "5"
    assert json.loads(out.read_text().splitlines()[6])["status"] == "lost"


def test_plot_and_overlay(tmp_path):
    plot, ov = tmp_path / "p.png", tmp_path / "o.avi"
    with Outputs(plot=str(plot), overlay=str(ov), fps=30.0) as outs:
        for r in _records(8):
            img = np.full((480, 640, 3), 90, np.uint8)
            outs.write(Frame(index=r.frame, t_s=r.t_s, t_capture_ns=0, left=img), r)
    png = cv2.imread(str(plot))
    assert png is not None and png.shape[1] == 900
    cap = cv2.VideoCapture(str(ov))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    assert len(frames) == 8 and frames[0].shape == (480, 640, 3)
    # marker circles are drawn in yellow (B low, G and R high) on ok frames near the marker positions
    f5 = frames[5].astype(int)
    yellow = (f5[..., 1] > 200) & (f5[..., 2] > 200) & (f5[..., 0] < 100)
    ys, xs = np.nonzero(yellow[200:280, 80:520])
    assert len(xs) > 20


def test_unwritable_paths_are_named(tmp_path):
    with pytest.raises(InputError, match="nodir"):
        Outputs(plot=str(tmp_path / "nodir" / "p.png"))
    with pytest.raises(InputError, match=r"\.png"):
        Outputs(plot=str(tmp_path / "p.jpg"))
    with pytest.raises(InputError, match="output file"):
        Outputs(out=str(tmp_path))  # a directory


def test_overlay_stereo_is_side_by_side_and_survives_error_frames(tmp_path):
    ov = tmp_path / "s.avi"
    q = np.column_stack([np.linspace(50, 250, 4), np.full(4, 120.0)])
    with Outputs(overlay=str(ov), fps=10.0) as outs:
        img = np.full((240, 320, 3), 60, np.uint8)
        ok = StrainRecord(frame=0, t_s=0.0, status="ok", strain=0.004, strain_sigma=0.0003,
                          markers_mm=np.column_stack([q, np.full(4, 60.0)]), markers_px_left=q,
                          markers_px_right=q - [20.0, 0.0])
        outs.write(Frame(index=0, t_s=0.0, t_capture_ns=0, left=img, right=img), ok)
        bad = StrainRecord(frame=1, t_s=0.1, status="error", reason="frame 1 cannot be decoded")
        outs.write(Frame(index=1, t_s=0.1, t_capture_ns=0, left=None, error="x"), bad)
    cap = cv2.VideoCapture(str(ov))
    shapes = []
    while True:
        got, f = cap.read()
        if not got:
            break
        shapes.append(f.shape)
    cap.release()
    assert shapes == [(240, 640, 3)] * 2


# ------------------------------------------------------------------ issue 13: never destroy, never half a line
def _old(path, text="old line 1\nold line 2\n"):
    path.write_text(text)
    return text


@pytest.mark.parametrize(("option", "path"), [
    ("csv_path", "/proc/x.csv"), ("plot", "/proc/x.png"), ("overlay", "/proc/x.avi"),
    ("plot", "{tmp}/missing/x.png"),            # no such directory
    ("csv_path", "{tmp}/o.jsonl/x.csv"),        # the "directory" is a file
    ("overlay", "{tmp}/o.txt"),                 # wrong extension
])
def test_a_failed_start_leaves_existing_outputs_intact(tmp_path, option, path):
    out, cs = tmp_path / "o.jsonl", tmp_path / "o.csv"
    old, old_csv = _old(out), _old(cs, "a,b\n")
    path = path.format(tmp=tmp_path)
    kwargs = {"out": str(out), "csv_path": str(cs), option: path}
    with pytest.raises(InputError, match=re.escape(path)):
        Outputs(**kwargs)
    assert out.read_text() == old
    assert cs.read_text() == old_csv


def test_the_same_file_twice_is_refused(tmp_path):
    out = tmp_path / "o.jsonl"
    old = _old(out)
    (tmp_path / "o.csv").symlink_to(out)
    with pytest.raises(InputError, match="same file"):
        Outputs(out=str(out), csv_path=str(tmp_path / "o.csv"))
    assert out.read_text() == old


def test_check_output_paths_names_the_option(tmp_path):
    with pytest.raises(InputError, match=r"--record .*x\.txt.*\.jsonl"):
        check_output_paths([("--record", "jsonl", str(tmp_path / "x.txt"))])
    with pytest.raises(InputError, match="--record.*is a directory"):
        check_output_paths([("--record", "jsonl", str(tmp_path))])
    src = tmp_path / "in.jsonl"
    src.write_text("{}\n")
    with pytest.raises(InputError, match="--record.*refusing to overwrite"):
        check_output_paths([("--record", "jsonl", str(src))], inputs=[str(src)])
    check_output_paths([("--record", "jsonl", str(tmp_path / "new" / "r.jsonl")), ("--csv", "csv", None)])
    assert not (tmp_path / "new").exists()  # a check creates nothing


def test_disk_full_names_the_file_and_keeps_complete_lines(tmp_path, monkeypatch):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    w = JsonlWriter("/dev/full")
    with pytest.raises(OutputError, match="/dev/full.*No space left"):
        w.write(next(_records(1)))
    w.close()
    # a regular file whose disk fills in the middle of a line: cut back to the last complete line
    out = tmp_path / "o.jsonl"
    w = JsonlWriter(str(out))
    recs = list(_records(4))
    for r in recs[:3]:
        w.write(r)
    real_write = os.write

    def half_then_full(fd, data):
        if fd == w.fileno():
            real_write(fd, bytes(data)[: len(data) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", half_then_full)
    with pytest.raises(OutputError, match=r"o\.jsonl.*No space left.*3 complete lines kept"):
        w.write(recs[3])
    monkeypatch.setattr(os, "write", real_write)
    w.close()
    lines = out.read_text().splitlines(keepends=True)
    assert len(lines) == 3 and all(ln.endswith("\n") for ln in lines)
    assert [StrainRecord.from_json(ln) for ln in lines] == recs[:3]


def test_plot_is_replaced_atomically(tmp_path, monkeypatch):
    plot = tmp_path / "p.png"
    plot.write_bytes(b"old plot")
    outs = Outputs(plot=str(plot))
    for r in _records(5):
        outs.write(None, r)
    from matplotlib.figure import Figure

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Figure, "savefig", full)
    with pytest.raises(OutputError, match=r"p\.png.*No space left"):
        outs.close()
    assert plot.read_bytes() == b"old plot"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png"]  # no temporary file left behind
