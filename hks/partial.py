"""Partial matching: is a scan a piece of a model, and which models is it a piece of?

Partial matching (:func:`partial_distance`, :func:`register`) uses the HKS to
*propose* correspondences and the shape to *verify* them: triangles of
candidate matches that preserve distances give rigid poses, and the pose under
which the scan's points lie on the model (trimmed point-to-plane ICP) scores the
pair.  A piece of a part lies exactly on that part and on no other, whatever
the cut; descriptor distances alone ranked the right part first for only about
a third of the scans of bench/matching.py (see the comment above
:data:`hks.registration.REGISTRATION_KEEP`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np
from scipy.spatial import cKDTree

from .correspondences import (
    Correspondences,
    LocalNormalization,
    Scales,
    common_times,
    local_descriptor_distances,
    pair_descriptors,
)
from .errors import HKSError
from .feature_sets import FeatureSet
from .registration import Registration, _no_correspondences, register

if TYPE_CHECKING:
    pass


PartialMethod = Literal["registration", "descriptor"]


def partial_distance(
    partial: FeatureSet,
    full: FeatureSet,
    *,
    method: PartialMethod = "registration",
    scales: Scales = "small",
    times: np.ndarray | None = None,
    normalize: LocalNormalization = "local",
    trim: float = 0.75,
) -> float:
    """Directed distance from a (possibly partial) scan to a complete model.

    ``method="registration"`` (default): the residual of :func:`register`, the
    trimmed point-to-plane distance of the scan to the model under the best
    rigid pose that the HKS features propose (in units of the scan's sampling
    size).  Measured on 8 families of engineering parts, 20-40 % cut away: the
    right part ranked first for 0.84-0.97 of the scans (see bench/matching.py).

    ``method="descriptor"``: the mean, over the partial's features, of the
    distance to the nearest feature of the full model, after dropping the worst
    ``1 - trim`` fraction (the features the cut itself creates near the scan's
    boundary match nothing on the complete model).  Pose-free and cheap, but
    measured at 0.34 on the same benchmark; use it to shortlist.

    Both are small when the partial is a piece of the full shape; not symmetric.

    Parameters
    ----------
    partial, full : FeatureSet
    method : {"registration", "descriptor"}
    scales : {"small", "spectral", "both"}
        Descriptor method only.  ``"small"`` (default): only the exact
        small-time HKS, which a piece shares with the whole; the spectral scales
        of a partial scan see its missing part.
    times : ndarray, optional
        Spectral times; defaults to :func:`common_times`.
    normalize : {"local", "heat_trace"}
    trim : float
        Fraction of the partial's features kept, in (0, 1] (descriptor method).

    Returns
    -------
    float
        ``inf`` if either side has no features (or no pose was found).
    """
    if method == "registration":
        return register(partial, full).residual
    if method != "descriptor":
        raise HKSError(f"unknown method {method!r}; use registration or descriptor", method=method)
    if not 0 < trim <= 1:
        raise HKSError("trim must be in (0, 1]", trim=trim)
    if len(partial) == 0 or len(full) == 0:
        return math.inf
    D = local_descriptor_distances(
        *pair_descriptors(partial, full, scales=scales, normalize=normalize, times=times)
    )
    D[partial.sign[:, None] != full.sign[None, :]] = np.inf
    inner = ~partial.near_boundary
    if inner.any():  # features on the cut describe the cut; if all are, use them anyway
        D = D[inner]
    best = np.sort(D.min(axis=1))
    best = best[np.isfinite(best)]
    if best.size == 0:
        return math.inf
    keep = max(1, math.ceil(trim * best.shape[0]))
    return float(best[:keep].mean())


def feature_distance(
    a: FeatureSet,
    b: FeatureSet,
    *,
    scales: Scales = "both",
    times: np.ndarray | None = None,
    normalize: LocalNormalization = "local",
    trim: float = 0.75,
) -> float:
    """Symmetric descriptor distance: the larger of both directions of
    :func:`partial_distance` with ``method="descriptor"``."""
    t = common_times(a, b) if times is None else times
    return max(
        partial_distance(
            a, b, method="descriptor", scales=scales, times=t, normalize=normalize, trim=trim
        ),
        partial_distance(
            b, a, method="descriptor", scales=scales, times=t, normalize=normalize, trim=trim
        ),
    )


def rank_partial(
    partial: FeatureSet, library: Sequence[FeatureSet], *, shortlist: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Rank complete models for a (partial) scan, best first (``similar?mode=partial``).

    Parameters
    ----------
    partial : FeatureSet
    library : sequence of FeatureSet
    shortlist : int, optional
        Register only against the ``shortlist`` models nearest by the pose-free
        descriptor distance (the others follow, ranked by it, with distance
        ``inf``); default all.  Registration costs ~50-100 ms a pair.

    Returns
    -------
    order : ndarray of shape (m,), int64
        Library indices, nearest first (ties by index).
    distances : ndarray of shape (m,)
        :func:`partial_distance` (registration residual) in that order.
    """
    m = len(library)
    d = np.full(m, np.inf)
    todo = np.arange(m)
    if shortlist is not None and shortlist < m:
        pre = np.array([partial_distance(partial, f, method="descriptor") for f in library])
        todo = np.lexsort((np.arange(m), pre))[: max(int(shortlist), 0)]
    for i in todo.tolist():
        d[i] = register(partial, library[i]).residual
    order = np.lexsort((np.arange(m), d)).astype(np.int64)
    return order, d[order]


def sample_correspondences(
    partial: FeatureSet,
    full: FeatureSet,
    registration: Registration,
    *,
    max_distance: float | None = None,
) -> Correspondences:
    """Dense correspondences of a registration: each scan sample point and its model point.

    The scan's farthest-point sample is moved by the registration's pose and
    paired with the nearest point of the model's sample; pairs farther apart
    than ``max_distance`` (default two model sample spacings) are dropped.

    Returns
    -------
    Correspondences
        Point indices of both clouds, scored ``exp(-(d / max_distance)^2)``,
        best first.
    """
    if (
        not math.isfinite(registration.residual)
        or partial.sample.shape[0] == 0
        or full.sample.shape[0] == 0
    ):
        return _no_correspondences()
    gate = 2.0 * full.sample_spacing if max_distance is None else float(max_distance)
    X = partial.sample @ registration.rotation.T + registration.translation
    d, j = cKDTree(full.sample).query(X)
    m = d <= gate
    sc = np.exp(-((d[m] / gate) ** 2))
    a = partial.sample_index[m]
    o = np.lexsort((a, -sc))
    return Correspondences(
        a_index=a[o], b_index=full.sample_index[j[m]][o], score=sc[o], distance=d[m][o]
    )
