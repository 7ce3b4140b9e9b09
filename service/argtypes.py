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


def strain_sigma_percent(text: str) -> float:
    """A strain sigma given in % strain (finite, > 0), returned as a fraction (``0.05`` -> ``0.0005``)."""
    return _finite_float(text, allow_zero=False, what="a positive number (% strain)",
                         what_finite="a positive finite number (% strain)") / 100.0


def add_max_strain_sigma_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--max-strain-sigma PCT`` of ``measure`` and ``serve`` (one definition): ``args.max_strain_sigma`` is a
    fraction, ``None`` when not given (the pipeline's default, :data:`stereo.estimator.MAX_SIGMA_STRAIN`; the help's
    0.05 % is checked against it in ``tests/service/test_serve_e2e.py``)."""
    parser.add_argument("--max-strain-sigma", type=strain_sigma_percent, metavar="PCT", default=None,
                        help="stereo: the largest strain sigma of an 'ok' frame, in %% strain (default 0.05: 4 sigma "
                             "= 0.2 %%); a less precise frame (blur, defocus, smoke, few markers) is 'lost' with the "
                             "reason 'strain too uncertain'")
