"""The kernel reference tests once more with ``NUMBA_DISABLE_JIT=1``: every compiled kernel of ``mono_core`` and
``stereo`` then runs as the Python it is written in (the lines a coverage tool sees; numba's typed semantics and
Python's can differ, e.g. integer overflow or a float turned int), against the same numpy references. One
subprocess (the setting is read when numba is imported), on fewer rendered frames: ~10 s on a quiet machine."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODULES = ("tests/mono_core/test_kernels_reference.py", "tests/stereo/test_kernels_reference.py",
           "tests/mono_core/test_spline.py")


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("NUMBA_DISABLE_JIT") == "1", reason="already without JIT")
def test_kernel_references_without_jit():
    env = dict(os.environ, NUMBA_DISABLE_JIT="1", SUTURE_KERNEL_REF_FRAMES="9")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *MODULES], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=900)
    tail = r.stdout[-3000:] + r.stderr[-2000:]
    assert r.returncode == 0, tail
    assert " passed" in r.stdout and "failed" not in r.stdout and "skipped" not in r.stdout, tail
