"""Shared by the view, preview and MCAP tests: a rendered scene with known lost frames, processes, ports.

The scene: the renderer's ``oblique`` suture on a 640x512 stereo rig (its true camera models as ``--rig``),
written as left/right PNG sequences (so that ``serve --fps`` sets the pace), with frames
:data:`BLANK_FRAMES` replaced by a uniform grey image in both views: the tracker finds no suture there
and those frames are ``lost``. Networking: loopback endpoints on free ports, scouting off (the service's
defaults), every process ended and every wait bounded.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.synthetic import SyntheticRig, preset, write_scenario

ROOT = Path(__file__).resolve().parents[3]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
N_FRAMES = 240
#: Frames blanked in both views (status ``lost``).
BLANK_FRAMES = range(150, 156)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(cond, timeout_s: float, period_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(period_s)
    return bool(cond())


def read_jsonl(path: Path) -> list[dict]:
    """The complete lines of a JSONL file."""
    if not path.exists():
        return []
    return [json.loads(x) for x in path.read_text(encoding="utf-8").splitlines(keepends=True) if x.endswith("\n")]


class Proc:
    """A ``python -m service.cli`` subprocess with its output in files."""

    def __init__(self, tmp_path: Path, name: str, args: list[str]) -> None:
        self.name, self.err_path = name, tmp_path / f"{name}.err"
        self._out = open(tmp_path / f"{name}.out", "w")  # noqa: SIM115 - closed in stop()
        self._err = open(self.err_path, "w")  # noqa: SIM115
        self.p = subprocess.Popen([sys.executable, "-m", "service.cli", *args], cwd=ROOT, env=ENV,
                                  stdout=self._out, stderr=self._err)

    def log(self) -> str:
        return self.err_path.read_text()[-4000:]

    def wait(self, timeout_s: float) -> int:
        try:
            return self.p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{self.name} did not finish within {timeout_s} s:\n{self.log()}")

    def stop(self) -> int:
        """SIGTERM, then kill after 10 s; returns the exit code."""
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=5)
        self._out.close()
        self._err.close()
        return self.p.returncode


@contextlib.contextmanager
def cli(tmp_path: Path, name: str, *args: str) -> Iterator[Proc]:
    """``suture-strain <args>`` as a subprocess; never left running."""
    proc = Proc(tmp_path, name, list(args))
    try:
        yield proc
    finally:
        proc.stop()


@pytest.fixture(scope="session")
def scene(tmp_path_factory) -> dict[str, Path]:
    """The rendered oblique scene (PNG sequences) with :data:`BLANK_FRAMES` blanked; its true rig."""
    rig = SyntheticRig.endoscope(width_px=640, height_px=512, f_px=550.0)
    paths = write_scenario(preset("oblique", rig=rig, n_frames=N_FRAMES), tmp_path_factory.mktemp("scene640"),
                           layout="png")
    grey = np.full((512, 640, 3), 128, np.uint8)
    for k in BLANK_FRAMES:
        for view in ("left", "right"):
            assert cv2.imwrite(str(paths[view] / f"{k:06d}.png"), grey)
    return paths


def source_args(scene: dict[str, Path], fps: float = 30.0) -> list[str]:
    return ["--rig", str(scene["rig"]), "--left", str(scene["left"] / "*.png"), "--right",
            str(scene["right"] / "*.png"), "--fps", f"{fps:g}"]


@pytest.fixture(scope="session")
def kit():
    """The helpers above, for the test modules (conftest is not importable under --import-mode=importlib)."""
    import types

    return types.SimpleNamespace(free_port=free_port, loopback=loopback, wait_until=wait_until, read_jsonl=read_jsonl,
                                 cli=cli, source_args=source_args, N_FRAMES=N_FRAMES, BLANK_FRAMES=BLANK_FRAMES)
