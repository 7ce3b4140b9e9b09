"""``mono_core.types``: the status vocabulary and the typed expected failure, light (standard library only)."""

from __future__ import annotations

import subprocess
import sys

from mono_core.types import STATUSES, Failure


def test_failure_is_a_status_and_a_reason():
    f = Failure("lost", "correlation 0.41 < 0.6")
    assert f.status in STATUSES and str(f) == "correlation 0.41 < 0.6" and f"{f}" == f.reason
    status, reason = f
    assert (status, reason) == ("lost", "correlation 0.41 < 0.6")
    g = f.prefixed("left view: ")
    assert g == Failure("lost", "left view: correlation 0.41 < 0.6") and f.reason == "correlation 0.41 < 0.6"
    assert isinstance(g, Failure) and not isinstance("a reason", Failure)


def test_the_shared_types_import_nothing_heavy():
    code = ("import sys, mono_core.types, mono_core.errors; "
            "print(sorted(m for m in ('numpy', 'dataclasses', 'inspect', 'numba', 'cv2') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
