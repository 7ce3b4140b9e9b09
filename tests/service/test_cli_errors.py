"""The command line on bad input: exit code 2 and one message naming the problem; help states units."""

import re

import cv2
import numpy as np
import pytest

from service.cli import main


def _run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_help_states_units(capsys):
    code, out, _ = _run(capsys, "--help")
    assert code == 0
    for cmd in ("measure", "calibrate", "serve", "listen", "demo", "render"):
        assert cmd in out
    code, out, _ = _run(capsys, "measure", "--help")
    assert code == 0
    flat = " ".join(out.split())
    assert "(mm" in flat and "(px)" in flat and "frames/s" in flat and "left camera frame" in flat
    # mono: what --rig does and what a mm reference assumes
    assert "computed from undistorted positions" in flat and "fronto-parallel" in flat and "L x f / Z" in flat


@pytest.mark.parametrize(("argv", "match"), [
    (["measure", "--left", "x.avi"], "--out"),                                   # missing required
    (["measure", "--left", "x.avi", "--out", "o.txt"], "--out.*jsonl"),
    (["measure", "--left", "x.avi", "--out", "o.jsonl", "--tare-frames", "0"], "--tare-frames.*positive"),
    (["measure", "--left", "x.avi", "--out", "o.jsonl", "--tare-frames", "ten"], "--tare-frames.*'ten'"),
    (["measure", "--left", "x.avi", "--out", "o.jsonl", "--reference-length-mm", "-3"],
     "--reference-length-mm.*'-3'"),
    (["measure", "--left", "x.avi", "--out", "o.jsonl", "--reference-length-mm", "nan"],
     "--reference-length-mm.*'nan'"),
    (["measure", "--left", "x.avi", "--out", "o.jsonl", "--working-distance-mm", "0"],
     "--working-distance-mm.*'0'"),
    (["measure", "--left", "x.avi", "--out", "o.jsonl", "--markers", "3"], "--markers.*'3'"),
    (["measure", "--left", "x.avi", "--out", "o.jsonl", "--markers", "2,2"], "--markers.*'2,2'"),
    (["measure", "--left", "x.avi", "--out", "o.jsonl", "--plot", "p.jpg"], "--plot.*png"),
    (["measure", "--left", "x.avi", "--out", "o.jsonl", "--overlay", "o.mp4"], "--overlay.*avi"),
    (["render", "--preset", "paper", "--out", "d", "--layout", "mkv"], "--layout"),
    (["nonsense"], "invalid choice"),
    (["-v", "-q", "measure"], "not allowed with"),
])
def test_argparse_errors_exit_2_naming_the_option(capsys, argv, match):
    code, _, err = _run(capsys, *argv)
    assert code == 2
    assert re.search(match, err), err


def _pngs(d, n, w=64, h=48):
    d.mkdir()
    for i in range(n):
        cv2.imwrite(str(d / f"{i:03d}.png"), np.full((h, w, 3), 100, np.uint8))
    return str(d / "*.png")


def test_source_and_option_errors_exit_2_naming_the_problem(capsys, tmp_path):
    out = str(tmp_path / "o.jsonl")
    cases = [
        (["--left", str(tmp_path / "missing.avi")], "missing.avi.*no such file"),
        (["--left", str(tmp_path / "none" / "*.png")], r"none/\*\.png.*matches no file"),
        (["--sbs", _pngs(tmp_path / "odd", 2, w=65), "--rig", str(tmp_path)], "width 65 px is odd"),
        (["--left", _pngs(tmp_path / "a", 2), "--right", _pngs(tmp_path / "b", 2)], "needs a calibrated rig"),
        (["--left", _pngs(tmp_path / "c", 2), "--rig", str(tmp_path)], "missing camera model file.*left.cameramodel"),
        # mono --reference-length-mm needs the scale: the camera model and the working distance
        (["--left", "x.avi", "--reference-length-mm", "40"],
         "missing --rig DIR .* and --working-distance-mm Z"),
        (["--left", "x.avi", "--reference-length-mm", "40", "--rig", str(tmp_path)],
         "fronto-parallel.*missing --working-distance-mm Z"),
        (["--left", "x.avi", "--reference-length-mm", "40", "--working-distance-mm", "60"],
         "missing --rig DIR \\(the camera model"),
        (["--left", "x.avi", "--working-distance-mm", "60"], "only used with --reference-length-mm"),
        (["--sbs", "x.avi", "--rig", str(tmp_path), "--working-distance-mm", "60"],
         "--working-distance-mm is for mono"),
        (["--left", "x.avi", "--reference-length-mm", "40", "--reference-length-px", "700"], "not both"),
        (["--sbs", "x.avi", "--left", "y.avi"], "--sbs excludes"),
        (["--right", "y.avi"], "--right needs --left"),
        (["--sbs", _pngs(tmp_path / "d", 2), "--rig", str(tmp_path / "norig")], "norig"),
        (["--sbs", _pngs(tmp_path / "e", 2), "--rig", str(tmp_path), "--one-point"], "--one-point"),
    ]
    for argv, match in cases:
        code, _, err = _run(capsys, "measure", *argv, "--out", out)
        assert code == 2, (argv, err)
        lines = [ln for ln in err.splitlines() if ln.startswith("suture-strain measure: error:")]
        assert len(lines) == 1 and re.search(match, lines[0]), (argv, err)
        assert "Traceback" not in err


def test_unwritable_output_is_named(capsys, tmp_path):
    code, _, err = _run(capsys, "measure", "--left", _pngs(tmp_path / "a", 2), "--out",
                        str(tmp_path / "no" / "such" / "dir" / "o.jsonl"), "--plot", str(tmp_path / "x" / "p.png"))
    assert code == 2 and "p.png" in err


@pytest.mark.parametrize(("cmd", "option"), [("calibrate", "--board"), ("serve", "--rig-id"),
                                             ("listen", "--rig-id"), ("demo", "--out")])
def test_delegated_subcommands_have_their_own_help(capsys, cmd, option):
    code, out, _ = _run(capsys, cmd, "--help")
    assert code == 0 and option in out


def test_a_broken_subcommand_module_surfaces_its_import_error(capsys, monkeypatch):
    """An import error is a bug or a broken install: it propagates (a traceback naming the module), it never
    becomes a usage error (exit 2) that hides the cause."""
    from service import cli
    monkeypatch.setitem(cli._DELEGATED, "demo", ("service.no_such_module", "add", "service.demo", "run", "demo"))
    with pytest.raises(ModuleNotFoundError, match="service.no_such_module"):
        main(["demo", "--whatever"])
    # its run module is imported when it runs (not for its help): its import error propagates then
    monkeypatch.setitem(cli._DELEGATED, "listen", ("service.listen", "add_listen_arguments", "service.no_such_run",
                                                   "run_listen", "listen"))
    code, out, _ = _run(capsys, "listen", "--help")
    assert code == 0 and "--rig-id" in out
    with pytest.raises(ModuleNotFoundError, match="service.no_such_run"):
        main(["listen", "--rig-id", "a"])
    # the other subcommands do not depend on it
    code, _, err = _run(capsys, "measure", "--left", "nope.avi", "--out", "o.jsonl")
    assert code == 2 and "nope.avi" in err


def test_serve_bad_rig_is_one_line_exit_2(capsys, tmp_path):
    code, _, err = _run(capsys, "serve", "--rig", str(tmp_path / "norig"), "--sbs", "x.avi", "--rig-id", "r1")
    assert code == 2 and "norig" in err and "Traceback" not in err


def test_render_unknown_preset(capsys, tmp_path):
    code, _, err = _run(capsys, "render", "--preset", "nope", "--out", str(tmp_path / "r"))
    assert code == 2 and "unknown preset 'nope'" in err


def test_output_may_not_overwrite_the_input(capsys, tmp_path):
    import shutil
    src = _pngs(tmp_path / "a", 1)
    video = tmp_path / "in.avi"
    shutil.copy(src.replace("*", "000"), video)  # any existing file will do
    code, _, err = _run(capsys, "measure", "--left", str(video), "--out", str(tmp_path / "o.jsonl"),
                        "--overlay", str(video))
    assert code == 2 and "--overlay" in err and "refusing to overwrite" in err
    assert video.stat().st_size > 0
