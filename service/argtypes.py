"""argparse ``type=`` validators shared by the service's subcommands (a bad value -> exit 2 naming it)."""

from __future__ import annotations

import argparse
import math


def positive_int(text: str) -> int:
    """An integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _finite_float(text: str, *, allow_zero: bool, what: str, what_finite: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if not (math.isfinite(value) and (value >= 0 if allow_zero else value > 0)):
        raise argparse.ArgumentTypeError(f"expected {what_finite}, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    return _finite_float(text, allow_zero=False, what="a positive number", what_finite="a positive finite number")


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    return _finite_float(text, allow_zero=True, what="a number >= 0", what_finite="a finite number >= 0")


def strain_fraction(text: str) -> float:
    """A strain as a fraction, finite and > -1 (0.002 = 0.2 %), e.g. a bound of ``--plausible-strain``."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > -1.0):
        raise argparse.ArgumentTypeError(f"expected a strain as a fraction > -1 (e.g. -0.05 or 0.30), got {text!r}")
    return value
