"""``measure`` under faults (issue 13): a failed start destroys nothing, a full disk is named and keeps every
complete line, documented exit codes, no traceback."""

import errno
import json
import os

import cv2
import numpy as np
import pytest

from service.cli import main

OLD = '{"old": "record 1"}\n{"old": "record 2"}\n'


def _run(capsys, *argv):
    code = main(["measure", *argv])
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def pngs(tmp_path_factory):
    """A few plain frames: the tracker finds no suture (status lost), enough to exercise the outputs."""
    d = tmp_path_factory.mktemp("frames")
    for i in range(4):
        cv2.imwrite(str(d / f"{i:03d}.png"), np.full((48, 64, 3), 100, np.uint8))
    return str(d / "*.png")


def _lines(path):
    text = path.read_text()
    assert text == "" or text.endswith("\n"), "the file ends in half a line"
    return [json.loads(ln) for ln in text.splitlines()]


@pytest.mark.parametrize("option", ["--csv", "--plot", "--overlay"])
def test_failed_start_keeps_the_existing_jsonl(capsys, tmp_path, pngs, option):
    out = tmp_path / "existing.jsonl"
    out.write_text(OLD)
    bad = "/proc/x" + {"--csv": ".csv", "--plot": ".png", "--overlay": ".avi"}[option]
    code, err = _run(capsys, "--left", pngs, "--out", str(out), option, bad)
    assert code == 2, err
    assert f"{option} '{bad}'" in err and "Traceback" not in err
    assert out.read_text() == OLD


def test_disk_full_is_exit_1_naming_the_file(capsys, tmp_path, pngs):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    code, err = _run(capsys, "--left", pngs, "--out", "/dev/full")
    assert code == 1, err
    assert "--out '/dev/full': cannot be written (No space left on device)" in err
    assert "Traceback" not in err
    # a full CSV device: its header fails before the JSONL is opened, so an existing JSONL is kept as it was
    out = tmp_path / "existing.jsonl"
    out.write_text(OLD)
    code, err = _run(capsys, "--left", pngs, "--out", str(out), "--csv", "/dev/full")
    assert code == 1 and "--csv '/dev/full'" in err and "Traceback" not in err
    assert out.read_text() == OLD


def test_disk_full_mid_run_keeps_every_complete_line(capsys, tmp_path, pngs, monkeypatch):
    """The disk fills while writing frame 2's line: half of it reaches the file; it is cut off again."""
    out = tmp_path / "m.jsonl"
    real_write = os.write
    state = {"lines": 0}

    def filling(fd, data):
        if os.path.realpath(f"/proc/self/fd/{fd}") == str(out):
            if state["lines"] == 2:
                real_write(fd, bytes(data)[: len(data) // 2])
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            state["lines"] += 1
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", filling)
    code, err = _run(capsys, "--left", pngs, "--out", str(out), "--csv", str(tmp_path / "m.csv"))
    monkeypatch.setattr(os, "write", real_write)
    assert code == 1, err
    assert f"--out '{out}': cannot be written (No space left on device); 2 complete lines kept" in err
    assert "Traceback" not in err
    assert [r["frame"] for r in _lines(out)] == [0, 1]
    assert len((tmp_path / "m.csv").read_text().splitlines()) == 1 + 2  # header + the same two records


def test_plot_that_cannot_be_written_at_the_end(capsys, tmp_path, pngs, monkeypatch):
    from matplotlib.figure import Figure

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(Figure, "savefig", full)
    out, plot = tmp_path / "m.jsonl", tmp_path / "m.png"
    plot.write_bytes(b"an older plot")
    code, err = _run(capsys, "--left", pngs, "--out", str(out), "--plot", str(plot))
    assert code == 1, err
    assert f"--plot '{plot}': cannot be written (No space left on device)" in err and "Traceback" not in err
    assert [r["frame"] for r in _lines(out)] == [0, 1, 2, 3]  # every record
    assert "4 frames" in err                                    # the summary is still printed
    assert plot.read_bytes() == b"an older plot"                # not replaced by a broken one


def test_outputs_are_replaced_only_after_the_checks(capsys, tmp_path, pngs):
    """A good run replaces the old JSONL; the plot and overlay appear whole, with no temporary file left."""
    out = tmp_path / "m.jsonl"
    out.write_text(OLD)
    code, err = _run(capsys, "--left", pngs, "--out", str(out), "--plot", str(tmp_path / "m.png"),
                     "--overlay", str(tmp_path / "m.avi"))
    assert code == 0, err
    assert [r["frame"] for r in _lines(out)] == [0, 1, 2, 3]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.avi", "m.jsonl", "m.png"]
    assert cv2.imread(str(tmp_path / "m.png")) is not None
