"""Project-wide exception types.

Expected failures (marker not found, degenerate geometry) are *values* with a reason (a status),
not exceptions. Exceptions are for programming and input errors, and all subclass
:class:`SutureStrainError`, so a caller (the CLI) can turn them into a clear message and exit code 2.
"""


class SutureStrainError(Exception):
    """Base class of every exception raised by suture-strain."""


class InputError(SutureStrainError, ValueError):
    """Bad input: a missing/unreadable file, a bad option value, inconsistent data.

    The message names the argument (file, frame, field) and the bad value.
    """


class SourceError(InputError):
    """A frame source cannot be opened or delivers unusable frames."""


class CalibrationError(SutureStrainError):
    """A calibration could not be computed or failed its quality gate."""
