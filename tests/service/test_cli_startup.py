"""The command line starts light: its help and its parsers import none of the heavy libraries.

What keeps ``suture-strain --help`` fast (``bench/bench_startup.py`` measures the time): a deterministic check
of what is imported, in a fresh interpreter, instead of a timing that a loaded machine would make flaky.
"""

import json
import subprocess
import sys

import pytest

HEAVY = ("numpy", "scipy", "cv2", "mrcal", "numba", "zenoh", "matplotlib", "mcap", "foxglove")

_PROBE = """
import contextlib, io, json, sys
from service.cli import main
with contextlib.redirect_stdout(io.StringIO()):
    code = main(json.loads(sys.argv[1]))
print(json.dumps({"code": code, "heavy": sorted(m for m in json.loads(sys.argv[2]) if m in sys.modules)}))
"""


def _imports_of(argv: list[str]) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(argv), json.dumps(HEAVY)],
        check=True,
        capture_output=True,
        text=True,
        timeout=120,
    )
    return json.loads(done.stdout.splitlines()[-1])


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["measure", "--help"],
        ["render", "--help"],
        ["demo", "--help"],
        ["calibrate", "--help"],
        ["serve", "--help"],
        ["listen", "--help"],
        ["view", "--help"],
        ["measure", "--left", "x.avi", "--out", "o.txt"],
        ["calibrate", "--out", "rig", "--square-mm", "-1"],
        ["serve", "--rig", "r", "--rig-id", "a", "--sbs", "x.avi", "--history-s", "x"],
    ],
)
def test_help_and_usage_errors_import_no_heavy_library(argv):
    got = _imports_of(argv)
    assert got["code"] == (0 if "--help" in argv else 2)
    assert got["heavy"] == [], f"{argv}: imported {got['heavy']}"


def test_subpixel_names_have_one_home():
    """The command line lists the tracker's own sub-pixel estimators (``mono_core.types``, read without numpy)."""
    from mono_core import markers, types
    from mono_core.tracker import TrackerConfig
    from service.cli import build_parser

    assert markers.SUBPIXEL_METHODS is types.SUBPIXEL_METHODS
    assert TrackerConfig().subpixel == types.SUBPIXEL_METHODS[0]
    sub = build_parser()._subparsers._group_actions[0].choices["measure"]  # noqa: SLF001 - argparse internals
    (action,) = [a for a in sub._actions if a.dest == "subpixel"]
    assert tuple(action.choices) == types.SUBPIXEL_METHODS


def test_status_alias_matches_the_record_schema():
    from mono_core.types import STATUSES
    from service.schema import STATUSES as RECORD_STATUSES

    assert STATUSES == RECORD_STATUSES


def test_delegated_subcommands_run_their_module():
    """A delegated subcommand's parser comes from its light arguments module and runs its module's function."""
    from service.cli import _DELEGATED, build_parser

    for name, (_args, _, run_module, run, _help) in _DELEGATED.items():
        sub = build_parser(name)._subparsers._group_actions[0].choices[name]  # noqa: SLF001 - argparse internals
        func = sub.get_default("func")
        assert func is not None and func.__name__ == f"{run_module}.{run}", name


def test_calibrate_runs_through_its_module(tmp_path, capsys):
    """``calibrate`` parsed from ``calib.args`` runs ``calib.cli.run``: its own input check answers (exit 2)."""
    from service.cli import main

    assert main(["calibrate", "--out", str(tmp_path / "rig")]) == 2
    assert "--board COLSxROWS and --square-mm are required" in capsys.readouterr().err
    assert not (tmp_path / "rig").exists()
