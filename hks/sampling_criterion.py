"""The seed paper's sampling criterion ``eps < rho / 16``, measured on a cloud.

Williams & Ilieş (section 3) extend Belkin, Sun & Wang's convergence proof of the
PCL to the condition that the cloud be an eps-sampling of the surface with
``eps < rho / 16``, rho the reach: the smallest radius of an edge or corner
blend.  Along sharp edges and vertices rho -> 0 and the criterion cannot hold.
:func:`sampling_criterion` estimates both sides from the points alone.

eps, two ways
    ``spacing`` is the project's sampling size ``sqrt(mean A_p)`` (given by the
    caller, who has the areas).  ``eps_cover`` estimates the *covering radius*
    of the paper's definition (every surface point within eps of a sample): the
    ``cover_quantile`` (0.99) quantile of the nearest-neighbour distance, times
    ``cover_factor`` (1).  Why this: for a locally uniform random (Poisson)
    sample, the distance from a sample to its nearest other sample has the same
    law as the distance from a random *surface point* to its nearest sample
    (Slivnyak), so its q-quantile is the radius that covers a fraction q of the
    surface.  The true supremum grows like ``sqrt(log n)`` and is set by one
    hole, so a high quantile is the robust version.  For jittered or lattice
    samplings the NN distance over-estimates the covering radius (triangular
    lattice: by sqrt(3)); the estimate errs on the safe side.  For uniform
    random sampling ``eps_cover ~ 1.21 spacing``.

rho, per point
    A quadric ``z = a x^2 + b xy + c y^2 + d x + e y + f`` is fitted by least
    squares to the point and its ``n_neighbors`` nearest neighbours in their PCA
    frame; the principal curvatures at the point come from the fitted first
    and second fundamental forms, and ``rho_p = 1 / max |kappa|``.  A curvature
    that is not significant against the fit's own residual (``significance``
    standard errors; noise on a flat face) gives ``rho_p = inf``.  On a smooth
    fillet of radius r larger than the neighbourhood radius R the fit returns
    about r; across a sharp 90 degree edge it returns about ``R / 2`` whatever the
    density (a quadratic fitted to ``|x|`` on ``[-R, R]`` has curvature
    ``1.9 / R``): the edge is "sharp at the sampling scale".  Points with
    ``rho_p < sharp_factor * R_p`` are flagged ``sharp``: their feature is not
    resolved by the sampling, and the true rho may be anything below R.

Verdict
    The criterion fails at a point when ``eps_cover >= rho_p / 16``.  If it
    fails on at most ``tolerance`` of the points, ``"holds"``; otherwise
    ``"fails_at_sharp_features"`` when most failing points are sharp (rho -> 0:
    no density makes the criterion hold there, only a fillet would), else
    ``"fails"`` (resolved but under-sampled blends: a denser scan would help,
    by the factor reported in ``n_points_needed``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numba import njit, prange
from scipy.spatial import cKDTree

from .errors import HKSError
from .neighbors import neighborhood_pca

Verdict = Literal["holds", "fails_at_sharp_features", "fails"]

RATIO = 16.0
"""The seed's ``eps < rho / 16``."""
DEFAULT_NEIGHBORS = 24
COARSE_FACTOR = 4  # a coarse scale keeps 1 point in 4: neighbourhoods twice as wide
MAX_COARSE_LEVELS = 2
DEFAULT_MAX_POINTS = 200_000  # ~2 s; the verdict of a subset is the cloud's


@dataclass(frozen=True)
class SamplingReport:
    """What :func:`sampling_criterion` measured.

    Attributes
    ----------
    spacing : float
        The caller's sampling size ``sqrt(mean A_p)`` (NaN if none was given).
    eps_cover : float
        Covering-radius estimate (the eps of the criterion).
    nn_median : float
        Median nearest-neighbour distance.
    rho_min : float
        Robust smallest feature radius: the ``rho_quantile`` quantile of
        ``radius`` (inf when the cloud shows no significant curvature).
    rho_resolved_min : float
        The same over the points whose feature is resolved (not ``sharp``).
    neighborhood_radius : float
        Median distance to the ``n_neighbors``-th neighbour (R): features with
        a radius below about R look sharp.
    fraction_failing : float
        Fraction of points where ``eps_cover >= radius / ratio``.
    fraction_sharp : float
        Fraction of points flagged sharp (rho below the sampling scale).
    verdict : {"holds", "fails_at_sharp_features", "fails"}
    n_points_needed : float
        Points needed (same part, same kind of sampling) for the criterion to
        hold at ``rho_resolved_min``: ``n (eps_cover / (rho_resolved_min / ratio))^2``;
        0 when it holds already, NaN when it fails at sharp features (no density
        helps there) or nothing is resolved.
    noise : float
        Median RMS residual of the quadric fits on non-sharp points: an
        estimate of the noise level (plus unresolved roughness).
    max_checked_radius : float
        Largest feature radius that the fits can tell from the noise (inf for a
        clean cloud); when it is below ``ratio * eps_cover`` the criterion could
        not be checked for every radius, and ``warning`` says so.
    warning : str or None
        One sentence for the job's diagnostics (None when the criterion holds
        and could be checked).
    radius : ndarray of shape (n,)
        Per-point feature-radius estimate rho_p (inf where flat).
    failing : ndarray of shape (n,)
        Per-point ``eps_cover >= radius / ratio``.
    sharp : ndarray of shape (n,)
        Per-point ``radius < sharp_factor * R_p``.
    evaluated : ndarray of shape (m,) or None
        Indices of the points the per-point arrays refer to, when a large
        cloud was judged on a subset (``max_points``); None when all were.
    """

    spacing: float
    eps_cover: float
    nn_median: float
    rho_min: float
    rho_resolved_min: float
    neighborhood_radius: float
    fraction_failing: float
    fraction_sharp: float
    verdict: Verdict
    n_points_needed: float
    noise: float
    ratio: float
    max_checked_radius: float
    warning: str | None
    radius: np.ndarray = field(repr=False)
    failing: np.ndarray = field(repr=False)
    sharp: np.ndarray = field(repr=False)
    evaluated: np.ndarray | None = field(default=None, repr=False)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready scalars (no per-point arrays; inf and NaN become None)."""

        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "spacing": num(self.spacing),
            "eps_cover": num(self.eps_cover),
            "nn_median": num(self.nn_median),
            "rho_min": num(self.rho_min),
            "rho_resolved_min": num(self.rho_resolved_min),
            "neighborhood_radius": num(self.neighborhood_radius),
            "ratio": self.ratio,
            "fraction_failing": self.fraction_failing,
            "fraction_sharp": self.fraction_sharp,
            "n_failing": int(self.failing.sum()),
            "n_evaluated": int(self.failing.size),
            "verdict": self.verdict,
            "n_points_needed": num(self.n_points_needed),
            "noise": num(self.noise),
            "max_checked_radius": num(self.max_checked_radius),
            "warning": self.warning,
        }


MIN_WALL_SPACINGS = 2.0
"""Walls thinner than this many sample spacings are not resolved (docs/accuracy.md)."""


@dataclass(frozen=True)
class WallReport:
    """The thinnest wall found and whether the sampling resolves it.

    Beside the ``eps < rho / 16`` verdict: a wall thinner than
    ``MIN_WALL_SPACINGS`` sample spacings puts both of its faces in one
    neighbourhood, which no operator built from the points alone untangles
    reliably (bench/accuracy.py: washer 0.9 spacings thick, 17-22 % mean
    eigenvalue error), so the report says which spacing would resolve it.

    Attributes
    ----------
    thickness : float
        Thinnest wall found (:func:`hks.surface_graph.wall_thickness`, by
        the kNN or at the kernel's reach, about 4 spacings); inf when none was
        seen.
    spacing : float
        The cloud's sampling size ``sqrt(mean A_p)``.
    fraction_of_points : float
        Fraction of the points that see the other face of a wall.
    n_points : int
    warning : str or None
        One sentence with the numbers, when the wall is not resolved.
    """

    thickness: float
    spacing: float
    fraction_of_points: float
    n_points: int

    @property
    def resolved(self) -> bool:
        return not self.thickness < MIN_WALL_SPACINGS * self.spacing

    @property
    def spacing_needed(self) -> float | None:
        return None if self.resolved else self.thickness / MIN_WALL_SPACINGS

    @property
    def n_points_needed(self) -> int | None:
        need = self.spacing_needed
        return None if need is None else math.ceil(self.n_points * (self.spacing / need) ** 2)

    @property
    def warning(self) -> str | None:
        need = self.spacing_needed
        if need is None:
            return None
        return (
            f"thin walls: the thinnest wall is {self.thickness:.3g} thick, "
            f"{self.thickness / self.spacing:.3g} sample spacings (seen by "
            f"{100 * self.fraction_of_points:.0f} % of the points); below "
            f"{MIN_WALL_SPACINGS:g} spacings the two faces of a wall are not told apart "
            f"reliably and the spectrum is off: sample with a spacing of at most {need:.3g} "
            f"(about {self.n_points_needed:.3g} points), now {self.spacing:.3g}"
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (``thickness`` and ``spacings`` None when no thin wall was seen)."""
        seen = math.isfinite(self.thickness)
        return {
            "thickness": float(self.thickness) if seen else None,
            "spacings": float(self.thickness / self.spacing) if seen else None,
            "fraction_of_points": float(self.fraction_of_points),
            "min_spacings": MIN_WALL_SPACINGS,
            "resolved": self.resolved,
            "spacing_needed": self.spacing_needed,
            "n_points_needed": self.n_points_needed,
            "warning": self.warning,
        }


def sampling_criterion(
    points: np.ndarray,
    *,
    spacing: float | None = None,
    n_neighbors: int = DEFAULT_NEIGHBORS,
    tree: cKDTree | None = None,
    ratio: float = RATIO,
    cover_quantile: float = 0.99,
    cover_factor: float = 1.0,
    rho_quantile: float = 0.005,
    tolerance: float = 0.002,
    significance: float = 3.5,
    sharp_factor: float = 1.0,
    max_points: int | None = DEFAULT_MAX_POINTS,
    seed: int = 0,
) -> SamplingReport:
    """Estimate eps and the feature radii of a cloud, and check ``eps < rho / 16``.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
        Cleaned points (duplicates removed).
    spacing : float, optional
        The operator's sampling size ``sqrt(mean A_p)``
        (:attr:`hks.LaplacianOperator.spacing`), reported alongside.
    n_neighbors : int
        Neighbours of each quadric fit (at least 10: six coefficients).
    tree : scipy.spatial.cKDTree, optional
        A tree of ``points`` to reuse.
    ratio : float
        The 16 of ``eps < rho / 16``.
    cover_quantile, cover_factor : float
        ``eps_cover = cover_factor * quantile(nn distance, cover_quantile)``.
    rho_quantile : float
        Quantile of the per-point radii reported as ``rho_min`` (robust to a
        few outliers; small enough to see a fillet covering 1 % of the part).
    tolerance : float
        Largest fraction of failing points for which the criterion "holds".
    significance : float
        A neighbourhood-median curvature below this many (median) standard
        errors of the fit reads as flat.
    sharp_factor : float
        ``rho_p < sharp_factor * R_p`` flags a feature unresolved by the sampling.
    max_points : int or None
        Larger clouds are judged on a seeded random subset of this many points
        (the radii need neighbourhoods, not every point): the feature radii are
        then those of the subset, eps is still the full cloud's (from the
        subset's nearest neighbours in the full cloud), and the per-point arrays
        of the report refer to ``evaluated``.  None: always use every point.
    seed : int
        Seeds the subset and the coarse scales.

    Returns
    -------
    SamplingReport
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise HKSError(f"points must have shape (n, 3), got {pts.shape}", shape=pts.shape)
    if n_neighbors < 10:
        raise HKSError("n_neighbors must be at least 10 for a quadric fit", n_neighbors=n_neighbors)
    n = pts.shape[0]
    if n < n_neighbors + 1:
        raise HKSError(
            f"the cloud has {n} points; the criterion needs at least {n_neighbors + 1}",
            n_points=n,
        )
    tree = tree if tree is not None else cKDTree(pts)
    n_total = n
    rng = np.random.default_rng(seed)
    evaluated: np.ndarray | None = None
    if max_points is not None and n > max(max_points, 4 * (n_neighbors + 1)):
        evaluated = np.sort(rng.choice(n, size=max_points, replace=False))
        # eps is the full cloud's: nearest neighbours of the subset in the full cloud
        nn_full = tree.query(pts[evaluated], k=2, workers=-1)[0][:, 1]
        pts = pts[evaluated]
        n = pts.shape[0]
        tree = cKDTree(pts)
    fine, nn, idx = _scale_radii(pts, tree, n_neighbors, significance)
    if evaluated is not None:
        nn = nn_full
    eps_cover = float(cover_factor * np.quantile(nn, cover_quantile))
    radius, reach, rms = fine.radius.copy(), fine.reach, fine.rms
    sharp = radius < sharp_factor * reach
    # where the noise hides, at the fine scale, curvatures near 1 / (16 eps) (the
    # ones that decide the criterion), coarser scales see them: a seeded quarter
    # of the points (neighbourhoods twice as wide), then a sixteenth.  A coarse
    # scale fills in only where the finer ones saw nothing significant.
    detect = fine.detect
    sub = np.arange(n)
    for _ in range(MAX_COARSE_LEVELS):
        m = sub.size // COARSE_FACTOR
        if detect <= 0.5 / (ratio * eps_cover) or m < 4 * (n_neighbors + 1):
            break
        sub = np.sort(rng.permutation(sub)[:m])
        sub_tree = cKDTree(pts[sub])
        coarse, _, _ = _scale_radii(pts[sub], sub_tree, n_neighbors, significance)
        _, near = sub_tree.query(pts, k=1, workers=-1)
        fill = ~np.isfinite(radius)
        radius[fill] = coarse.radius[near[fill]]
        sharp[fill] = coarse.radius[near[fill]] < sharp_factor * coarse.reach[near[fill]]
        detect = coarse.detect
    hidden = detect > 1.0 / (ratio * eps_cover)
    failing = eps_cover >= radius / ratio
    # a sharp edge also bends the fits of the points whose neighbourhood only
    # reaches it (moderate "radii" up to R away): they fail because of the edge
    near_sharp = sharp[idx].any(axis=1)
    frac_fail = float(failing.mean())
    frac_sharp = float(sharp.mean())
    rho_min = _low_quantile(radius, rho_quantile)
    resolved = radius[~sharp]
    rho_res = _low_quantile(resolved, rho_quantile) if resolved.size else math.inf
    noise = float(np.median(rms[~sharp])) if resolved.size else math.nan
    if frac_fail <= tolerance:
        verdict: Verdict = "holds"
    elif near_sharp[failing].mean() >= 0.5:
        verdict = "fails_at_sharp_features"
    else:
        verdict = "fails"
    if verdict == "holds":
        needed = 0.0
    elif verdict == "fails_at_sharp_features":
        needed = math.nan  # rho -> 0 there: no density makes the criterion hold
    elif math.isfinite(rho_res):
        needed = float(n_total * (eps_cover / (rho_res / ratio)) ** 2)
    else:
        needed = math.nan
    warning = _warning(verdict, eps_cover, rho_min, rho_res, frac_fail, ratio, needed)
    if hidden:
        # the coarsest scale cannot tell curvatures below ``detect`` from the noise
        note = (
            f"the noise (~{noise:.3g}) hides feature radii above {1.0 / detect:.3g}, so the "
            f"criterion eps < rho/{int(ratio)} (eps = {eps_cover:.3g}) could not be checked "
            "for blends that large"
        )
        warning = note if warning is None else f"{warning}; {note}"
    return SamplingReport(
        spacing=float(spacing) if spacing is not None else math.nan,
        eps_cover=eps_cover,
        nn_median=float(np.median(nn)),
        rho_min=rho_min,
        rho_resolved_min=rho_res,
        neighborhood_radius=float(np.median(reach)),
        fraction_failing=frac_fail,
        fraction_sharp=frac_sharp,
        verdict=verdict,
        n_points_needed=needed,
        noise=noise,
        ratio=float(ratio),
        max_checked_radius=1.0 / detect if detect > 0 else math.inf,
        warning=warning,
        radius=radius,
        failing=failing,
        sharp=sharp,
        evaluated=evaluated,
    )


def _low_quantile(values: np.ndarray, q: float) -> float:
    # "lower" picks an observed value: no interpolation between a radius and inf
    return float(np.quantile(values, q, method="lower"))


@njit(cache=True, parallel=True)
def _fit_quadrics(
    pts: np.ndarray, idx: np.ndarray, reach: np.ndarray, frames: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quadric fit at every point: curvature, its variance factor, residual.

    Row ``i`` of ``idx`` lists the point itself and its neighbours.  Coordinates
    are taken in the neighbourhood's PCA frame (``frames[i]``, eigenvectors by
    ascending eigenvalue, from :func:`hks.neighbors.neighborhood_pca`) and scaled
    by ``reach[i]`` so that the 6 x 6 normal equations are well conditioned in any
    units.

    Returns
    -------
    kmax : ndarray of shape (n,)
        Largest |principal curvature| at the point, in units of 1 / reach.
    var : ndarray of shape (n,)
        ``max(inv_aa, inv_cc, inv_bb / 4)`` of the inverse normal matrix: the
        curvature's standard error is ``2 sigma sqrt(var)`` for noise sigma (in
        units of reach).
    rms : ndarray of shape (n,)
        RMS residual of the fit, in length units.
    """
    n, k = idx.shape
    kmax = np.empty(n)
    var = np.empty(n)
    rms = np.empty(n)
    for i in prange(n):
        R = reach[i] if reach[i] > 0 else 1.0
        px, py, pz = pts[i, 0], pts[i, 1], pts[i, 2]
        vec = frames[i]  # columns: normal, second, first tangent
        A = np.zeros((6, 6))
        rhs = np.zeros(6)
        f = np.empty(6)
        for j in range(k):
            q = idx[i, j]
            d0 = (pts[q, 0] - px) / R
            d1 = (pts[q, 1] - py) / R
            d2 = (pts[q, 2] - pz) / R
            z = d0 * vec[0, 0] + d1 * vec[1, 0] + d2 * vec[2, 0]
            v = d0 * vec[0, 1] + d1 * vec[1, 1] + d2 * vec[2, 1]
            u = d0 * vec[0, 2] + d1 * vec[1, 2] + d2 * vec[2, 2]
            f[0] = u * u
            f[1] = u * v
            f[2] = v * v
            f[3] = u
            f[4] = v
            f[5] = 1.0
            for a in range(6):
                rhs[a] += f[a] * z
                for b in range(a, 6):
                    A[a, b] += f[a] * f[b]
        for a in range(6):
            A[a, a] += 1e-12  # degenerate (collinear) neighbourhoods stay solvable
            for b in range(a):
                A[a, b] = A[b, a]
        inv = np.linalg.inv(A)
        beta = inv @ rhs
        rss = 0.0
        for j in range(k):
            q = idx[i, j]
            d0 = (pts[q, 0] - px) / R
            d1 = (pts[q, 1] - py) / R
            d2 = (pts[q, 2] - pz) / R
            z = d0 * vec[0, 0] + d1 * vec[1, 0] + d2 * vec[2, 0]
            v = d0 * vec[0, 1] + d1 * vec[1, 1] + d2 * vec[2, 1]
            u = d0 * vec[0, 2] + d1 * vec[1, 2] + d2 * vec[2, 2]
            r = z - (beta[0] * u * u + beta[1] * u * v + beta[2] * v * v)
            r -= beta[3] * u + beta[4] * v + beta[5]
            rss += r * r
        # shape operator I^-1 II of the graph z(u, v) at the origin (slopes d, e)
        a2, b2, c2, d, e = beta[0], beta[1], beta[2], beta[3], beta[4]
        w = 1.0 / np.sqrt(1.0 + d * d + e * e)
        i11, i12, i22 = 1.0 + d * d, d * e, 1.0 + e * e
        h11, h12, h22 = 2 * a2 * w, b2 * w, 2 * c2 * w
        det_i = i11 * i22 - i12 * i12
        s11 = (i22 * h11 - i12 * h12) / det_i
        s12 = (i22 * h12 - i12 * h22) / det_i
        s21 = (i11 * h12 - i12 * h11) / det_i
        s22 = (i11 * h22 - i12 * h12) / det_i
        tr = s11 + s22
        disc = np.sqrt(max(tr * tr - 4 * (s11 * s22 - s12 * s21), 0.0))
        kmax[i] = 0.5 * max(abs(tr + disc), abs(tr - disc))
        var[i] = max(max(inv[0, 0], inv[2, 2]), 0.25 * inv[1, 1])
        rms[i] = np.sqrt(rss / k) * R
    return kmax, var, rms


@dataclass(frozen=True)
class _Scale:
    radius: np.ndarray  # 1 / kappa_max, inf where not significant
    reach: np.ndarray  # R_p at this scale
    rms: np.ndarray
    detect: float  # smallest curvature this scale can tell from the noise


def _scale_radii(
    pts: np.ndarray, tree: cKDTree, k: int, significance: float
) -> tuple[_Scale, np.ndarray, np.ndarray]:
    """Radii at one scale (k neighbours), nearest-neighbour distances, neighbours."""
    dist, idx = tree.query(pts, k=k + 1, workers=-1)
    idx = np.ascontiguousarray(idx, dtype=np.int64)
    reach = np.ascontiguousarray(dist[:, -1])
    frames = np.ascontiguousarray(neighborhood_pca(pts, idx, relative_to=pts)[1])
    kmax, var, rms = _fit_quadrics(pts, idx, reach, frames)
    # the noise is a property of the scan, not of the point: a per-point residual
    # would also contain the misfit of a quadric to a sharp edge and hide it
    sigma = float(np.median(rms))
    safe = np.where(reach > 0, reach, 1.0)
    kappa = kmax / safe
    se = 2.0 * (sigma / safe) * np.sqrt(var) / safe
    # median over the neighbourhood: the fits' noise is nearly independent from
    # point to point, so the median removes the low tail that noise gives single
    # radii, while a sharp edge's band of high curvature (about R wide) survives.
    # Measured on noisy planes (40k points, noise 0.1-1.5 spacings) the smoothed
    # kappa / se never exceeds 2.8: a significance of 3.5 leaves flat faces flat.
    mid = idx.shape[1] // 2
    kappa_med = np.partition(kappa[idx], mid, axis=1)[:, mid]
    se_med = np.partition(se[idx], mid, axis=1)[:, mid]
    significant = (kappa_med > significance * se_med) & (kappa_med > 0)
    with np.errstate(divide="ignore"):
        radius = np.where(significant, 1.0 / np.where(kappa_med > 0, kappa_med, 1.0), np.inf)
    detect = float(significance * np.median(se))
    return _Scale(radius, reach, rms, detect), dist[:, 1], idx


def _warning(
    verdict: Verdict,
    eps: float,
    rho_min: float,
    rho_res: float,
    frac_fail: float,
    ratio: float,
    needed: float,
) -> str | None:
    if verdict == "holds":
        return None
    r = int(ratio)
    if verdict == "fails_at_sharp_features":
        return (
            f"sampling criterion eps < rho/{r} fails at sharp features: "
            f"{100 * frac_fail:.1f} % of the points (eps = {eps:.3g}) lie where the edge or corner "
            f"radius is below the sampling scale (rho_min ~ {rho_min:.3g}); the PCL's convergence "
            "guarantee does not cover them and the HKS near edges and corners is biased"
        )
    more = f"; about {needed:.3g} points would be needed" if math.isfinite(needed) else ""
    return (
        f"sampling criterion eps < rho/{r} fails: eps = {eps:.3g} but the smallest resolved "
        f"feature radius is {rho_res:.3g} (needs eps < {rho_res / ratio:.3g}) on "
        f"{100 * frac_fail:.1f} % of the points{more}"
    )
