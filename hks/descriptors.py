"""A global shape descriptor per cloud, and distances between descriptors.

Two blocks, both intrinsic (so invariant to pose) and both area-normalised (so
invariant to the sampling's point count and density, which change the point
areas but not their sum):

``spectrum``
    ``log(lambda_i * A / (4 pi i))`` for the first ``m`` non-zero eigenvalues:
    Shape-DNA (Reuter et al. 2006) divided by Weyl's asymptote
    ``lambda_i ~ 4 pi i / A``, so that every entry is of order 0 and no index
    dominates the distance.
``hks``
    For ``n_times`` area-normalised times ``t = tau * A``, the area-weighted
    quantiles of ``log(A h_t(x) / Z(t))`` with ``Z(t) = sum_i exp(-lambda_i t)``
    the heat trace: the heat-trace-normalised HKS distribution (Sun et al.
    2009), which says how heat concentrates (corners, thin parts) rather than
    how much there is.  Quantiles instead of histograms: no bins to choose, and
    they move continuously with the shape.

Both use only the first ``m`` modes, so two clouds analysed with different
numbers of eigenpairs (>= m + 1) get comparable descriptors; ``tau_min`` is
tied to ``m`` (``exp(-lambda_m t) <= ~1 %`` at the smallest time) so that the
truncation does not cut through a time that still sees the dropped modes.

Measured (8 families of engineering parts, 5 instances each with +-8 %
dimension changes, 3-6k points, non-uniform density, random poses, 50
eigenpairs; leave-one-out): Shape-DNA alone top-1 0.95 / mAP 0.93 on clean
clouds; the HKS block alone 1.00 / 0.995; both (the default, HKS weighted 2)
1.00 / 0.965 clean, 1.00 / 0.973 with noise of 1 % of the bbox diagonal, and
noisy queries against the clean library 1.00.  Neither block helps partial
scans (0.2-0.3): see :mod:`hks.partial`.

Scale: everything above is scale-invariant (``t`` and ``h`` are area-scaled).
Size enters only through an extra coordinate ``size_weight * log sqrt(A)``,
which :meth:`GlobalDescriptor.vector` zeroes in ``scale_invariant`` mode, so a
part scanned in millimetres matches the same part in metres only in that mode.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import HKSError

if TYPE_CHECKING:  # the pipeline imports nothing from here; avoid the cycle at run time
    from .pipeline import AnalysisResult

DESCRIPTOR_VERSION = 1


class InsufficientSpectrumError(HKSError):
    """The spectrum has fewer non-zero eigenvalues than the descriptor needs."""

    code = "insufficient_spectrum"


class IncompatibleDescriptorsError(HKSError):
    """Two descriptors were made with different parameters and cannot be compared."""

    code = "incompatible_descriptors"


@dataclass(frozen=True)
class DescriptorParams:
    """Tunables of the global descriptor (keep them equal across a library).

    Attributes
    ----------
    n_eigenvalues : int
        ``m``: non-zero eigenvalues used (the cloud needs ``m + components``
        eigenpairs).
    n_times : int
        Number of area-normalised times.
    tau_min, tau_max : float
        Time range in units of the area ``A`` (``t = tau A``); ``tau_min`` of
        ``None`` means ``0.37 / m``.
    n_quantiles : int
        Quantiles of the HKS distribution per time, evenly in [0.05, 0.95].
    spectrum_weight, hks_weight, size_weight : float
        Weights of the blocks in the Euclidean distance (each block is divided
        by the square root of its length, so a weight is a per-block RMS).
    """

    n_eigenvalues: int = 30
    n_times: int = 10
    tau_min: float | None = None
    tau_max: float = 0.2
    n_quantiles: int = 10
    spectrum_weight: float = 1.0
    hks_weight: float = 2.0
    size_weight: float = 0.5

    def taus(self) -> np.ndarray:
        lo = self.tau_min if self.tau_min is not None else 0.37 / self.n_eigenvalues
        if not 0 < lo < self.tau_max:
            raise HKSError("need 0 < tau_min < tau_max", tau_min=lo, tau_max=self.tau_max)
        return np.geomspace(lo, self.tau_max, self.n_times)

    def quantiles(self) -> np.ndarray:
        return np.linspace(0.05, 0.95, self.n_quantiles)


@dataclass(frozen=True)
class GlobalDescriptor:
    """The global descriptor of one cloud.

    Attributes
    ----------
    spectrum : ndarray of shape (m,)
        ``log(lambda_i A / (4 pi i))``, i = 1..m.
    hks : ndarray of shape (n_times, n_quantiles)
        Area-weighted quantiles of ``log(A h_t / Z(t))`` at ``t = tau A``.
    log_area : float
        ``log A`` (total mass).
    params : DescriptorParams
    version : int
    """

    spectrum: np.ndarray
    hks: np.ndarray
    log_area: float
    params: DescriptorParams = field(default_factory=DescriptorParams)
    version: int = DESCRIPTOR_VERSION

    def vector(self, *, scale_invariant: bool = False) -> np.ndarray:
        """The weighted flat vector whose Euclidean distance is the descriptor distance.

        Returns
        -------
        ndarray of shape (m + n_times * n_quantiles + 1,)
            The last entry is the size coordinate, 0 when ``scale_invariant``.
        """
        p = self.params
        s = p.spectrum_weight * self.spectrum / math.sqrt(self.spectrum.size)
        h = p.hks_weight * self.hks.ravel() / math.sqrt(self.hks.size)
        size = 0.0 if scale_invariant else p.size_weight * 0.5 * self.log_area
        return np.concatenate([s, h, [size]])

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (the worker stores this; :meth:`from_dict` reads it back)."""
        return {
            "version": self.version,
            "params": asdict(self.params),
            "spectrum": self.spectrum.tolist(),
            "hks": self.hks.tolist(),
            "log_area": self.log_area,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GlobalDescriptor:
        return cls(
            spectrum=np.asarray(d["spectrum"], dtype=np.float64),
            hks=np.asarray(d["hks"], dtype=np.float64),
            log_area=float(d["log_area"]),
            params=DescriptorParams(**d["params"]),
            version=int(d["version"]),
        )


def weighted_quantiles(values: np.ndarray, weights: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Quantiles of each column of ``values`` under point weights.

    The weighted empirical CDF puts each sample at the middle of its weight,
    interpolated linearly (the weighted analogue of numpy's "hazen" rule), so
    duplicating every point leaves the result unchanged: a density-free
    quantile.

    Parameters
    ----------
    values : ndarray of shape (n,) or (n, T)
    weights : ndarray of shape (n,)
    q : ndarray of shape (Q,)
        In [0, 1].

    Returns
    -------
    ndarray of shape (Q,) or (T, Q)
    """
    v = np.asarray(values, dtype=np.float64)
    one = v.ndim == 1
    V = v[:, None] if one else v
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (V.shape[0],) or np.any(w < 0) or not w.sum() > 0:
        raise HKSError("weights must be non-negative, of shape (n,), with a positive sum")
    out = np.empty((V.shape[1], np.asarray(q).size))
    total = w.sum()
    for j in range(V.shape[1]):
        o = np.argsort(V[:, j], kind="stable")
        cw = np.cumsum(w[o])
        pos = (cw - 0.5 * w[o]) / total
        out[j] = np.interp(q, pos, V[o, j])
    return out[0] if one else out


def global_descriptor(
    eigenvalues: np.ndarray,
    eigenvectors: np.ndarray,
    mass: np.ndarray,
    *,
    params: DescriptorParams | None = None,
) -> GlobalDescriptor:
    """The global descriptor of a cloud from its spectrum.

    Parameters
    ----------
    eigenvalues : ndarray of shape (k,)
        Ascending; exact zeros for the connected components (as
        :func:`hks.laplacian_spectrum` returns them).
    eigenvectors : ndarray of shape (n, k)
        M-orthonormal.
    mass : ndarray of shape (n,)
        Point areas.
    params : DescriptorParams, optional

    Returns
    -------
    GlobalDescriptor

    Raises
    ------
    InsufficientSpectrumError
        Fewer than ``params.n_eigenvalues`` non-zero eigenvalues.
    """
    p = params or DescriptorParams()
    lam = np.asarray(eigenvalues, dtype=np.float64)
    phi = np.asarray(eigenvectors, dtype=np.float64)
    m_arr = np.asarray(mass, dtype=np.float64)
    if phi.ndim != 2 or phi.shape != (m_arr.shape[0], lam.shape[0]):
        raise HKSError(
            "eigenvectors must have shape (n, k) matching mass (n,) and eigenvalues (k,)"
        )
    if np.any(~np.isfinite(lam)) or np.any(lam < 0):
        raise HKSError("eigenvalues must be finite and non-negative")
    area = float(m_arr.sum())
    if not area > 0:
        raise HKSError("the total mass must be positive", area=area)
    n_zero = int(np.count_nonzero(lam == 0))
    m = int(p.n_eigenvalues)
    if lam.shape[0] - n_zero < m:
        raise InsufficientSpectrumError(
            f"the descriptor needs {m} non-zero eigenvalues, the spectrum has "
            f"{lam.shape[0] - n_zero}; analyse with n_eigenpairs >= {m + max(n_zero, 1)}",
            required=m,
            available=lam.shape[0] - n_zero,
        )
    order = np.argsort(lam, kind="stable")
    keep = order[: n_zero + m]  # the zero modes and the first m non-zero ones
    lam_k, phi_k = lam[keep], phi[:, keep]
    i = np.arange(1, m + 1)
    spectrum = np.log(lam_k[n_zero:] * area / (4.0 * math.pi * i))
    t = p.taus() * area
    decay = np.exp(-np.outer(lam_k, t))  # (m + zeros, T)
    h = (phi_k * phi_k) @ decay  # (n, T)
    z = decay.sum(axis=0)
    tiny = np.finfo(np.float64).tiny
    logh = np.log(np.maximum(h * (area / z)[None, :], tiny))
    hks = weighted_quantiles(logh, m_arr, p.quantiles())
    return GlobalDescriptor(spectrum=spectrum, hks=hks, log_area=math.log(area), params=p)


def descriptor_of(
    result: AnalysisResult, *, params: DescriptorParams | None = None
) -> GlobalDescriptor:
    """:func:`global_descriptor` of an :class:`hks.AnalysisResult`."""
    return global_descriptor(result.eigenvalues, result.eigenvectors, result.mass, params=params)


def _check_compatible(descs: Sequence[GlobalDescriptor]) -> None:
    if not descs:
        return
    p0, v0 = descs[0].params, descs[0].version
    for d in descs[1:]:
        if d.params != p0 or d.version != v0:
            raise IncompatibleDescriptorsError(
                "descriptors made with different parameters or versions cannot be compared",
                params=[asdict(p0), asdict(d.params)],
                versions=[v0, d.version],
            )


def descriptor_matrix(
    descriptors: Sequence[GlobalDescriptor], *, scale_invariant: bool = False
) -> np.ndarray:
    """Stack descriptor vectors for fast ranking (what the service keeps in memory).

    Returns
    -------
    ndarray of shape (n_clouds, n_features)
    """
    _check_compatible(descriptors)
    if not descriptors:
        return np.zeros((0, 0))
    return np.vstack([d.vector(scale_invariant=scale_invariant) for d in descriptors])


def descriptor_distance(
    a: GlobalDescriptor, b: GlobalDescriptor, *, scale_invariant: bool = False
) -> float:
    """Euclidean distance of the weighted descriptor vectors (symmetric, 0 on equal)."""
    _check_compatible([a, b])
    va = a.vector(scale_invariant=scale_invariant)
    vb = b.vector(scale_invariant=scale_invariant)
    return float(np.linalg.norm(va - vb))


def rank_descriptors(
    query: np.ndarray, library: np.ndarray, *, limit: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Library rows nearest to a query vector, nearest first (ties by row).

    Parameters
    ----------
    query : ndarray of shape (n_features,)
        ``GlobalDescriptor.vector(...)`` of the query.
    library : ndarray of shape (n_clouds, n_features)
        :func:`descriptor_matrix` of the library, same mode.
    limit : int, optional

    Returns
    -------
    indices : ndarray of shape (r,), int64
    distances : ndarray of shape (r,)
    """
    q = np.asarray(query, dtype=np.float64).ravel()
    L = np.asarray(library, dtype=np.float64)
    if L.ndim != 2 or (L.shape[0] and L.shape[1] != q.shape[0]):
        raise IncompatibleDescriptorsError(
            "the query and the library have different lengths", query=q.shape, library=L.shape
        )
    d = np.sqrt(np.maximum(((L - q[None, :]) ** 2).sum(axis=1), 0.0))
    order = np.lexsort((np.arange(d.shape[0]), d))
    if limit is not None:
        order = order[: max(int(limit), 0)]
    return order.astype(np.int64), d[order]
