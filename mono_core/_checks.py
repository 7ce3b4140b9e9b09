"""Input validation shared by the mono_core modules (raises :class:`~mono_core.errors.InputError`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import InputError


def check_image(image: Any, *, name: str = "image") -> np.ndarray:
    """Return ``image`` as a uint8 ``(H, W)`` or ``(H, W, 3)`` array with contiguous pixels, or raise InputError.

    Not copied when its pixels are contiguous within rows (any row stride, e.g. one view of a side-by-side
    stereo frame ``frame[:, :W]``); copied otherwise.
    """
    if not isinstance(image, np.ndarray):
        raise InputError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise InputError(f"{name} must be uint8, got dtype {image.dtype}")
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise InputError(f"{name} must have shape (H, W) or (H, W, 3), got {image.shape}")
    if image.shape[0] < 16 or image.shape[1] < 16:
        raise InputError(f"{name} is too small: shape {image.shape} (need at least 16x16 px)")
    px = image.itemsize * (1 if image.ndim == 2 else 3)
    if image.strides[-1] != image.itemsize or (image.ndim == 3 and image.strides[1] != px) or image.strides[0] < 0:
        return np.ascontiguousarray(image)
    return image


def check_positive(value: Any, *, name: str, allow_none: bool = False, integer: bool = False,
                   minimum: float = 0.0, inclusive: bool = False) -> None:
    """Raise InputError unless ``value`` is a finite number > ``minimum`` (>= when ``inclusive``)."""
    if value is None and allow_none:
        return
    ok_type = isinstance(value, (int, np.integer)) if integer else isinstance(value, (int, float, np.number))
    if isinstance(value, bool) or not ok_type:
        kind = "an integer" if integer else "a number"
        raise InputError(f"{name} must be {kind}, got {value!r}")
    if not np.isfinite(value) or (value < minimum if inclusive else value <= minimum):
        rel = ">=" if inclusive else ">"
        raise InputError(f"{name} must be {rel} {minimum}, got {value!r}")
