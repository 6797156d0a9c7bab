"""Turn raw scanner points into a cloud the Laplacian can use.

Order of operations (each step sees only what the previous ones kept):

1. validate shape and finiteness, and the ``max_points`` limit;
2. centre on the input's bounding-box centre, in float64, *before* any distance
   is computed: scanner coordinates carry offsets of ~1e6 m, and squared
   distances of 1e6-sized numbers lose every digit below a millimetre;
3. drop exact duplicates, then near duplicates (closer than
   ``dedup_tolerance * spacing``), keeping the lowest input index of each cluster;
4. optionally drop statistical outliers;
5. optionally voxel-downsample, keeping a real input point per voxel;
6. re-centre on the cleaned cloud's bounding box and check the geometry.

Every kept point remembers its row in the input (``input_index``, strictly
increasing), so results can be reported against the file the user uploaded.
All steps are deterministic: the same input gives bit-identical output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from .errors import DegenerateGeometryError, InvalidCloudError, TooFewPointsError

# s2/s1 below this (PCA singular values) means the points lie on a line; float64
# rounding of centred coordinates puts a true line at ~1e-15, a genuinely thin
# strip of a part (a wire, an edge scan) is well above 1e-6.
COLLINEAR_RTOL = 1e-6
# neighbours used for the robust spacing estimate
_SPACING_NEIGHBORS = 8
# a median needs only a sample: query at most this many (evenly strided) points
_SPACING_SAMPLE = 50_000


@dataclass(frozen=True)
class PointCloud:
    """A cleaned, centred point cloud and the map back to its input.

    Attributes
    ----------
    points : ndarray of shape (n, 3), float64
        Cleaned points, centred: ``points + offset`` are the input coordinates.
    input_index : ndarray of shape (n,), int64
        Row of each point in the input (file order), strictly increasing.
    n_input : int
        Number of points in the input before cleaning.
    offset : ndarray of shape (3,), float64
        The centre that was subtracted.
    n_duplicates : int
        Points dropped as exact or near duplicates.
    n_outliers : int
        Points dropped as statistical outliers (0 unless asked for).
    format : str or None
        ``"ply"``, ``"pcd"``, ... when the cloud was read from a file.
    warnings : tuple of str
        Sentences for the user about what cleaning changed.
    """

    points: np.ndarray
    input_index: np.ndarray
    n_input: int
    offset: np.ndarray
    n_duplicates: int
    n_outliers: int
    format: str | None = None
    warnings: tuple[str, ...] = ()

    @property
    def n_points(self) -> int:
        """Number of cleaned points."""
        return int(self.points.shape[0])

    @property
    def original_points(self) -> np.ndarray:
        """Cleaned points in input coordinates, shape (n, 3)."""
        return self.points + self.offset


def clean_points(
    points: np.ndarray,
    *,
    dedup_tolerance: float = 1e-6,
    remove_outliers: bool = False,
    outlier_neighbors: int = 16,
    outlier_std_ratio: float = 3.0,
    voxel_size: float | None = None,
    min_points: int = 30,
    max_points: int | None = None,
) -> PointCloud:
    """Validate, centre, de-duplicate and optionally thin a raw point cloud.

    Parameters
    ----------
    points : array_like of shape (n, 3)
        Raw coordinates, any real dtype.  Other shapes are rejected (readers
        pick the xyz columns themselves).
    dedup_tolerance : float
        Points closer than ``dedup_tolerance * spacing`` to an earlier point are
        near duplicates; ``spacing`` is a robust estimate of the typical
        nearest-neighbour distance.  ``0`` drops exact duplicates only.
    remove_outliers : bool
        Drop points whose mean distance to their ``outlier_neighbors`` nearest
        neighbours exceeds the mean of that quantity by ``outlier_std_ratio``
        standard deviations.
    outlier_neighbors : int
    outlier_std_ratio : float
    voxel_size : float or None
        If given, keep one point per cubic voxel of this edge length (in input
        units): the input point nearest the voxel's centroid, ties to the lower
        input index.
    min_points : int
        Fewer cleaned points than this raise :class:`TooFewPointsError`.
    max_points : int or None
        More *input* points than this raise :class:`InvalidCloudError`.

    Returns
    -------
    PointCloud

    Raises
    ------
    InvalidCloudError
        Wrong shape or dtype, NaN/Inf coordinates, coordinates so large that
        squared distances overflow, more than ``max_points`` points.
    TooFewPointsError
        Fewer than ``min_points`` points after cleaning.
    DegenerateGeometryError
        All points identical, or all points on one line.

    Notes
    -----
    Near-duplicate clusters are the connected components of the "closer than
    the tolerance" graph, so a chain of near duplicates collapses to its first
    point even if its ends are further apart than the tolerance; at the default
    tolerance (a millionth of the spacing) that needs a million-point chain.
    """
    _check_options(
        dedup_tolerance, outlier_neighbors, outlier_std_ratio, voxel_size, min_points, max_points
    )
    raw = _as_coordinates(points)
    n_input = raw.shape[0]
    if max_points is not None and n_input > max_points:
        raise InvalidCloudError(
            f"the cloud has {n_input} points; the limit is {max_points}",
            n_points=n_input,
            max_points=max_points,
        )
    if n_input == 0:
        raise TooFewPointsError(
            f"the cloud has no points; at least {min_points} are needed",
            n_points=0,
            required=min_points,
        )
    _check_finite(raw)

    centre = _bbox_centre(raw)
    _check_extent(raw, centre)
    pts = raw - centre
    pts += 0.0  # -0.0 -> +0.0: equal points are then bitwise equal too (hashing, caching)

    keep = _first_of_exact_duplicates(pts)
    if keep.size == 1 and n_input > 1:
        raise DegenerateGeometryError(f"all {n_input} points are identical", n_points=n_input)
    if dedup_tolerance > 0 and keep.size > 1:
        keep = keep[_first_of_near_duplicates(pts[keep], dedup_tolerance)]
    n_duplicates = n_input - keep.size
    if keep.size == 1 and n_input > 1:
        raise DegenerateGeometryError(
            f"all {n_input} points are identical (within the de-duplication tolerance)",
            n_points=n_input,
        )

    n_outliers = 0
    if remove_outliers and keep.size > 2:
        inlier = _statistical_inliers(pts[keep], outlier_neighbors, outlier_std_ratio)
        n_outliers = int(keep.size - np.count_nonzero(inlier))
        keep = keep[inlier]

    n_before_voxel = keep.size
    if voxel_size is not None:
        keep = keep[_voxel_representatives(pts[keep], voxel_size)]

    warnings: list[str] = []
    if n_duplicates:
        warnings.append(f"dropped {n_duplicates} duplicate points")
    if n_outliers:
        warnings.append(f"dropped {n_outliers} outlier points")
    if keep.size < n_before_voxel:
        warnings.append(
            f"voxel downsampling at {voxel_size:g} kept {keep.size} of {n_before_voxel} points"
        )

    if keep.size < min_points:
        raise TooFewPointsError(
            f"the cloud has {keep.size} points after cleaning (of {n_input} in the input); "
            f"at least {min_points} are needed",
            n_points=int(keep.size),
            required=min_points,
        )

    kept = pts[keep]
    # re-centre on what survived; exact enough because kept is already small-valued
    centre2 = _bbox_centre(kept)
    kept = kept - centre2
    kept += 0.0
    _check_not_collinear(kept)
    offset = centre + centre2
    precision = _precision_warning(offset, kept)
    if precision:
        warnings.append(precision)
    keep = keep.astype(np.int64, copy=False)
    return PointCloud(
        points=kept,
        input_index=keep,
        n_input=int(n_input),
        offset=offset,
        n_duplicates=int(n_duplicates),
        n_outliers=n_outliers,
        warnings=tuple(warnings),
    )


def _check_options(
    dedup_tolerance: float,
    outlier_neighbors: int,
    outlier_std_ratio: float,
    voxel_size: float | None,
    min_points: int,
    max_points: int | None,
) -> None:
    if not (math.isfinite(dedup_tolerance) and dedup_tolerance >= 0):
        raise ValueError(f"dedup_tolerance must be finite and >= 0, got {dedup_tolerance}")
    if outlier_neighbors < 1:
        raise ValueError(f"outlier_neighbors must be >= 1, got {outlier_neighbors}")
    if not (math.isfinite(outlier_std_ratio) and outlier_std_ratio > 0):
        raise ValueError(f"outlier_std_ratio must be finite and > 0, got {outlier_std_ratio}")
    if voxel_size is not None and not (math.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel_size must be finite and > 0, got {voxel_size}")
    if min_points < 1:
        raise ValueError(f"min_points must be >= 1, got {min_points}")
    if max_points is not None and max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")


def _as_coordinates(points: np.ndarray) -> np.ndarray:
    """Return the input as a fresh C-contiguous float64 (n, 3) array."""
    try:
        arr = np.asarray(points)
    except (ValueError, TypeError) as exc:  # ragged nested lists
        raise InvalidCloudError(f"the points are not an (n, 3) array of numbers: {exc}") from exc
    if arr.dtype.kind not in "biuf":
        raise InvalidCloudError(
            f"the points must be real numbers, got an array of dtype {arr.dtype}",
            dtype=str(arr.dtype),
        )
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidCloudError(
            f"the points must be an array of shape (n, 3), got shape {arr.shape}",
            shape=list(arr.shape),
        )
    return np.array(arr, dtype=np.float64, order="C", copy=True)


def _check_finite(raw: np.ndarray) -> None:
    bad = ~np.isfinite(raw).all(axis=1)
    n_bad = int(np.count_nonzero(bad))
    if n_bad:
        first = int(np.argmax(bad))
        raise InvalidCloudError(
            f"{n_bad} of {raw.shape[0]} points have NaN or infinite coordinates "
            f"(the first is row {first})",
            n_bad=n_bad,
            first_bad_row=first,
        )


def _bbox_centre(pts: np.ndarray) -> np.ndarray:
    lo = pts.min(axis=0)
    hi = pts.max(axis=0)
    # halves first: (lo + hi) overflows for coordinates near the float64 maximum
    return lo * 0.5 + hi * 0.5


def _check_extent(raw: np.ndarray, centre: np.ndarray) -> None:
    """Refuse coordinates whose squared distances would overflow (or underflow) float64."""
    with np.errstate(over="ignore", invalid="ignore", under="ignore"):
        half = np.maximum(raw.max(axis=0) - centre, centre - raw.min(axis=0))
        diag2 = float(np.sum((2.0 * half) ** 2))
    biggest = float(np.max(np.abs(raw)))
    if not math.isfinite(diag2):
        raise InvalidCloudError(
            f"the coordinates are too large (up to {biggest:.3g}): squared distances across "
            "the cloud overflow double precision; rescale the points",
            max_abs_coordinate=biggest,
        )
    if diag2 < np.finfo(np.float64).tiny and np.any(half > 0):
        raise InvalidCloudError(
            f"the coordinates are too small: the cloud spans only {float(np.max(2 * half)):.3g} "
            "units, and squared distances underflow double precision; rescale the points",
            extent=[float(v) for v in 2 * half],
        )


def _first_of_exact_duplicates(pts: np.ndarray) -> np.ndarray:
    """Indices of the first occurrence of each distinct row, increasing."""
    n = pts.shape[0]
    idx = np.arange(n)
    # lexsort keys are last-major; the index key makes the first occurrence lead each run
    order = np.lexsort((idx, pts[:, 2], pts[:, 1], pts[:, 0]))
    s = pts[order]
    new = np.empty(n, dtype=bool)
    new[0] = True
    np.any(s[1:] != s[:-1], axis=1, out=new[1:])
    return np.sort(order[new])


def robust_spacing(pts: np.ndarray, tree: cKDTree | None = None) -> float:
    """Typical nearest-neighbour distance of distinct points.

    Parameters
    ----------
    pts : ndarray of shape (m, 3)
        Distinct points (no exact duplicates), m >= 2.
    tree : cKDTree, optional
        A tree already built on ``pts``.

    Returns
    -------
    float
        ``max(median d_1, median d_k / sqrt(k))`` with ``d_j`` the distance to
        the j-th neighbour and ``k = min(8, m - 1)``, over an evenly strided
        sample of at most 50 000 points (deterministic).  The second term is the
        nearest-neighbour distance implied by the k-th neighbour on a surface
        (d_k grows like sqrt(k) in 2-D) and keeps the estimate from collapsing
        when most points have a near twin (a cloud merged with a jittered copy
        of itself), where the median of d_1 alone is the jitter.
    """
    m = pts.shape[0]
    k = min(_SPACING_NEIGHBORS, m - 1)
    if tree is None:
        tree = cKDTree(pts)
    sample = pts[:: max(1, m // _SPACING_SAMPLE)]
    d, _ = tree.query(sample, k=k + 1, workers=-1)
    d1 = float(np.median(d[:, 1]))
    dk = float(np.median(d[:, k])) / math.sqrt(k)
    return max(d1, dk)


def _first_of_near_duplicates(pts: np.ndarray, tolerance: float) -> np.ndarray:
    """Positions (into ``pts``) of the first point of each near-duplicate cluster."""
    m = pts.shape[0]
    tree = cKDTree(pts)
    tol = tolerance * robust_spacing(pts, tree)
    if not tol > 0:
        return np.arange(m)
    pairs = tree.query_pairs(tol, output_type="ndarray")
    if pairs.size:
        d = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1)
        pairs = pairs[d < tol]  # query_pairs is inclusive; "closer than" is strict
    if pairs.size == 0:
        return np.arange(m)
    graph = sparse.coo_matrix(
        (np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(m, m)
    )
    _, label = csgraph.connected_components(graph, directed=False)
    # component labels are arbitrary, but each component's lowest position is not
    _, first = np.unique(label, return_index=True)
    return np.sort(first)


def _statistical_inliers(pts: np.ndarray, n_neighbors: int, std_ratio: float) -> np.ndarray:
    """Boolean mask of points whose mean kNN distance is not anomalously large."""
    k = min(n_neighbors, pts.shape[0] - 1)
    d, _ = cKDTree(pts).query(pts, k=k + 1, workers=-1)
    mean_d = d[:, 1:].mean(axis=1)
    mu = float(mean_d.mean())
    sd = float(mean_d.std())
    return mean_d <= mu + std_ratio * sd


def _voxel_representatives(pts: np.ndarray, voxel_size: float) -> np.ndarray:
    """Positions (increasing) of the point nearest each occupied voxel's centroid."""
    m = pts.shape[0]
    lo = pts.min(axis=0)
    span = (pts.max(axis=0) - lo) / voxel_size
    if float(span.max()) >= 2.0**52:
        raise InvalidCloudError(
            f"voxel_size {voxel_size:g} is too small for a cloud spanning "
            f"{float((pts.max(axis=0) - lo).max()):.3g} units",
            voxel_size=voxel_size,
        )
    cell = np.floor((pts - lo) / voxel_size).astype(np.int64)
    idx = np.arange(m)
    order = np.lexsort((idx, cell[:, 2], cell[:, 1], cell[:, 0]))
    c = cell[order]
    start = np.empty(m, dtype=bool)
    start[0] = True
    np.any(c[1:] != c[:-1], axis=1, out=start[1:])
    group_sorted = np.cumsum(start) - 1
    bounds = np.flatnonzero(start)
    counts = np.diff(np.append(bounds, m))
    centroid = np.add.reduceat(pts[order], bounds, axis=0) / counts[:, None]
    d2 = np.sum((pts[order] - centroid[group_sorted]) ** 2, axis=1)
    # within each voxel: smallest distance, then lowest input position
    pick = np.lexsort((order, d2, group_sorted))
    firsts = pick[np.flatnonzero(np.r_[True, np.diff(group_sorted[pick]) != 0])]
    return np.sort(order[firsts])


def _precision_warning(offset: np.ndarray, pts: np.ndarray) -> str | None:
    """A sentence when the input's offset leaves little float64 resolution for the part."""
    size = float(np.max(pts.max(axis=0) - pts.min(axis=0)))
    far = float(np.max(np.abs(offset)))
    resolution = float(np.spacing(far))
    if size > 0 and resolution > 1e-8 * size:
        return (
            f"the coordinates carry a large offset ({far:.3g}) for a part {size:.3g} "
            f"across: the input can resolve only {resolution:.2g} units there"
        )
    return None


def _check_not_collinear(pts: np.ndarray) -> None:
    n = pts.shape[0]
    if n < 3:
        raise DegenerateGeometryError(
            f"{n} point{'s' if n != 1 else ''} cannot sample a surface", n_points=n
        )
    s = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    if s[1] <= COLLINEAR_RTOL * s[0]:
        raise DegenerateGeometryError(
            f"the {n} points are collinear (they lie on one line, so they sample no surface)",
            n_points=n,
            singular_values=[float(v) for v in s],
        )


def representatives(raw_points: np.ndarray, cloud: PointCloud) -> np.ndarray:
    """For every input point, the cleaned point that stands for it.

    Kept points stand for themselves; a dropped duplicate, outlier or
    voxel-thinned point is represented by the nearest cleaned point, so per-point
    results (signatures, labels) can be returned for every point of the file.

    Parameters
    ----------
    raw_points : ndarray of shape (n_input, 3)
        The points given to :func:`clean_points`, in input order.
    cloud : PointCloud
        Its result.

    Returns
    -------
    ndarray of shape (n_input,), int64
        Indices into ``cloud.points``.
    """
    raw = np.asarray(raw_points, dtype=np.float64)
    if raw.shape[0] != cloud.n_input:
        raise InvalidCloudError(
            f"raw_points has {raw.shape[0]} rows; the cloud was cleaned from {cloud.n_input}"
        )
    rep = np.full(cloud.n_input, -1, dtype=np.int64)
    rep[cloud.input_index] = np.arange(cloud.points.shape[0], dtype=np.int64)
    missing = np.flatnonzero(rep < 0)
    if missing.size:
        # NaN rows never reach here: clean_points rejects the whole cloud
        _, nearest = cKDTree(cloud.points).query(raw[missing] - cloud.offset, workers=-1)
        rep[missing] = nearest
    return rep
