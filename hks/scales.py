"""Which column of a signature a query means: ``scale`` (an index), ``t`` (a time) or
the default, and the named defaults.

Every ``?scale=``/``?t=`` of the HTTP API, and the core's :func:`hks.shape_analysis.maxima_of`,
resolve through :func:`resolve_scale`.  The default depends on what is asked for,
and is named:

``"middle"`` (:func:`middle_scale`, ``n_times // 2``)
    One-ring maxima and renders: the middle of the log-spaced times, where both
    the fine features and the overall shape show.
``"large_t"`` (:func:`large_t_scale`, :data:`LARGE_T_FRACTION` of the way up)
    Persistent maxima, highlights and the default segmentation: at large t the
    HKS of a part is dominated by its few most prominent features (a cube's
    corners), which is what these queries are about.

:data:`DEFAULT_SCALE` maps each kind of maxima to its default.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np

from .errors import HKSError

ScaleDefault = Literal["middle", "large_t"]

LARGE_T_FRACTION = 0.75
"""Default scale of persistent maxima: three quarters of the way up the log-spaced
times.  On a cube the corners are the persistent maxima from about a quarter of the
default range to its end (the 8th/9th persistence ratio is ~100 over that span);
three quarters sits well inside it and is what "large t" means in the tests."""


def middle_scale(n_times: int) -> int:
    """The ``"middle"`` default: column ``n_times // 2``."""
    return int(n_times) // 2


def large_t_scale(n_times: int) -> int:
    """The ``"large_t"`` default: column ``round(LARGE_T_FRACTION * (n_times - 1))``."""
    return round(LARGE_T_FRACTION * (int(n_times) - 1))


DEFAULTS = {"middle": middle_scale, "large_t": large_t_scale}

#: default scale of each kind of maxima (``GET .../maxima?kind=``, :func:`maxima_of`)
DEFAULT_SCALE: dict[str, ScaleDefault] = {"one_ring": "middle", "persistent": "large_t"}


class ScaleError(HKSError):
    """A scale query that names no column: both ``scale`` and ``t``, an index out of
    range, or a non-positive time.  ``data["reason"]`` is ``"both"``, ``"range"``
    or ``"time"``."""

    code = "invalid_scale"


def nearest_scales(times: np.ndarray, wanted: Sequence[float]) -> list[int]:
    """Index of the stored time nearest each wanted one, on a log scale (the times
    are log-spaced, so this is the perceptually nearest scale)."""
    logt = np.log(np.asarray(times, dtype=np.float64))
    return [int(np.argmin(np.abs(logt - math.log(t)))) for t in wanted]


def resolve_scale(
    times: np.ndarray,
    *,
    scale: int | None = None,
    t: float | None = None,
    default: ScaleDefault = "large_t",
) -> int:
    """The one column a query asks for: ``scale`` (checked), the column nearest ``t``
    in log, or the named ``default``.

    Raises
    ------
    ScaleError
        Both given, an index out of range, or a non-positive ``t``.
    """
    n = int(np.asarray(times).shape[0])
    if scale is not None and t is not None:
        raise ScaleError("give scale or t, not both", reason="both")
    if scale is not None:
        if not 0 <= int(scale) < n:
            raise ScaleError(
                f"scale {scale} out of range 0..{n - 1}", reason="range", scale=scale, n_times=n
            )
        return int(scale)
    if t is not None:
        if not t > 0:
            raise ScaleError("t must be positive", reason="time", t=t)
        return nearest_scales(times, [t])[0]
    return DEFAULTS[default](n)
