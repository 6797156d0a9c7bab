"""Local descriptors of feature points, their distances and correspondences.

Normalisation of the local descriptor (``normalize``):

    ``log(h_t(x) / Z(t))``, Sun et al.'s scaling.  At small t
    ``Z(t) ~ A / (4 pi t)``, so it subtracts ``log A``: two complete copies of
    a part agree, but a partial scan with 70 % of the area is shifted by
    ``log 0.7`` at every scale.
``"local"`` (default)
    ``log(4 pi t h_t(x))``: the same as heat-trace normalisation times the
    area at small t, but with no global quantity in it, so a piece and the
    whole agree where the heat has not yet reached the missing part.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from .errors import HKSError
from .feature_sets import FeatureSet

if TYPE_CHECKING:
    pass


LocalNormalization = Literal["local", "heat_trace"]
Scales = Literal["small", "spectral", "both"]


def common_times(
    a: FeatureSet, b: FeatureSet, *, n_times: int = 8, span: float = 0.5
) -> np.ndarray:
    """A log-spaced time grid both spectra resolve.

    From the larger of the two ``t_resolved`` up to a fraction ``span`` (in log
    scale) of the way to the smaller ``t_global``: the small times see local
    geometry, which a partial scan shares with its complete model; the largest
    ones see the whole part, which it does not.

    Returns
    -------
    times : ndarray of shape (n_times,)
    """
    lo = max(a.t_resolved, b.t_resolved)
    top = min(a.t_global, b.t_global)
    if not 0 < span <= 1:
        raise HKSError("span must be in (0, 1]", span=span)
    hi = lo * (top / lo) ** span if top > lo else 2.0 * lo
    return np.geomspace(lo, max(hi, lo * 1.5), int(n_times))


def local_descriptors(
    features: FeatureSet, times: np.ndarray, *, normalize: LocalNormalization = "local"
) -> np.ndarray:
    """Multi-scale log HKS of each feature (see the module docstring for ``normalize``).

    Returns
    -------
    ndarray of shape (m, n_times)
    """
    t = np.asarray(times, dtype=np.float64).ravel()
    h = features.hks(t)
    tiny = np.finfo(np.float64).tiny
    if normalize == "local":
        return np.log(np.maximum(h * (4.0 * math.pi * t)[None, :], tiny))
    if normalize == "heat_trace":
        z = np.exp(-np.outer(features.eigenvalues, t)).sum(axis=0)
        return np.log(np.maximum(h / z[None, :], tiny))
    raise HKSError(f"unknown normalize {normalize!r}; use local or heat_trace")


def local_descriptor_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """RMS difference (over times) of every pair of local descriptors.

    Returns
    -------
    ndarray of shape (m_a, m_b)
    """
    A = np.asarray(a, dtype=np.float64)
    B = np.asarray(b, dtype=np.float64)
    d2 = ((A[:, None, :] - B[None, :, :]) ** 2).mean(axis=2)
    return np.sqrt(d2)


def pair_descriptors(
    a: FeatureSet,
    b: FeatureSet,
    *,
    scales: Scales = "small",
    normalize: LocalNormalization = "local",
    times: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Local descriptors of two feature sets on the scales both resolve.

    ``scales="small"`` uses the exact small-time HKS on the exponents both
    clouds resolve; ``"spectral"`` the spectral HKS on ``times`` (default
    :func:`common_times`); ``"both"`` concatenates them.  When the two clouds
    share no small time (very different sampling), ``"small"`` falls back to
    ``"spectral"``.

    Returns
    -------
    da : ndarray of shape (m_a, d)
    db : ndarray of shape (m_b, d)
    """
    if scales not in ("small", "spectral", "both"):
        raise HKSError(f"unknown scales {scales!r}; use small, spectral or both")
    blocks_a: list[np.ndarray] = []
    blocks_b: list[np.ndarray] = []
    if scales in ("small", "both"):
        common, ia, ib = np.intersect1d(
            a.small_t_exponents, b.small_t_exponents, assume_unique=True, return_indices=True
        )
        if common.size:
            blocks_a.append(a.small_t[:, ia])
            blocks_b.append(b.small_t[:, ib])
    if scales in ("spectral", "both") or not blocks_a:
        t = common_times(a, b) if times is None else np.asarray(times, dtype=np.float64)
        blocks_a.append(local_descriptors(a, t, normalize=normalize))
        blocks_b.append(local_descriptors(b, t, normalize=normalize))
    return np.hstack(blocks_a), np.hstack(blocks_b)


@dataclass(frozen=True)
class Correspondences:
    """Matched feature points of two clouds.

    Attributes
    ----------
    a_index, b_index : ndarray of shape (c,), int64
        Point indices in cloud a and cloud b.
    score : ndarray of shape (c,)
        ``exp(-d / score_scale)`` of the descriptor distance ``d``, in (0, 1].
    distance : ndarray of shape (c,)
        The descriptor distances.
    """

    a_index: np.ndarray
    b_index: np.ndarray
    score: np.ndarray
    distance: np.ndarray

    def __len__(self) -> int:
        return int(self.a_index.shape[0])


def match_features(
    a: FeatureSet,
    b: FeatureSet,
    *,
    scales: Scales = "both",
    times: np.ndarray | None = None,
    normalize: LocalNormalization = "local",
    mutual: bool = True,
    max_distance: float | None = None,
    score_scale: float = 0.1,
) -> Correspondences:
    """Correspondences between the feature points of two clouds.

    Each feature of ``a`` is paired with its nearest feature of ``b`` in
    descriptor space; with ``mutual`` only pairs that are each other's nearest
    are kept (one-to-one, and robust to features that exist on one side only,
    as on a partial scan).

    Parameters
    ----------
    a, b : FeatureSet
    scales : {"both", "small", "spectral"}
        Which descriptor (see :func:`pair_descriptors`); ``"both"`` adds the
        larger spectral scales, which tell apart features that look alike
        locally (the corners of a box of different edge lengths).
    times : ndarray, optional
        Spectral times; defaults to :func:`common_times`.
    normalize : {"local", "heat_trace"}
    mutual : bool
    max_distance : float, optional
        Drop pairs farther apart than this in descriptor space.
    score_scale : float
        Descriptor distance at which the score is ``1/e`` (log-HKS units).

    Returns
    -------
    Correspondences
        Sorted by decreasing score, then by ``a_index``.
    """
    if len(a) == 0 or len(b) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Correspondences(empty, empty.copy(), np.zeros(0), np.zeros(0))
    D = local_descriptor_distances(
        *pair_descriptors(a, b, scales=scales, normalize=normalize, times=times)
    )
    j = np.argmin(D, axis=1)  # first minimum: deterministic ties
    i = np.arange(D.shape[0])
    keep = np.ones(i.shape[0], dtype=bool)
    if mutual:
        keep &= np.argmin(D, axis=0)[j] == i
    d = D[i, j]
    if max_distance is not None:
        keep &= d <= max_distance
    i, j, d = i[keep], j[keep], d[keep]
    score = np.exp(-d / score_scale)
    order = np.lexsort((a.points[i], -score))
    return Correspondences(
        a_index=a.points[i][order],
        b_index=b.points[j][order],
        score=score[order],
        distance=d[order],
    )
