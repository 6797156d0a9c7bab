"""Heat Kernel Signature from a spectrum.

``h_t(x) = sum_i exp(-lambda_i t) phi_i(x)^2`` (Sun, Ovsjanikov & Guibas 2009),
with M-orthonormal eigenvectors so that h is a density per unit area.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import HKSError
from .spectrum import Spectrum

LN10x4 = 4.0 * math.log(10.0)


def default_times(spectrum: Spectrum | np.ndarray, n_scales: int = 100) -> np.ndarray:
    """Log-spaced times from ``4 ln10 / lambda_k`` to ``4 ln10 / lambda_1``.

    ``lambda_1`` is the smallest non-zero eigenvalue: the zero modes (one per
    connected component) carry no scale.

    Returns
    -------
    times : ndarray of shape (n_scales,)
        Ascending.
    """
    vals = spectrum.eigenvalues if isinstance(spectrum, Spectrum) else np.asarray(spectrum)
    pos = vals[vals > 0]
    if pos.size < 2:
        raise HKSError("default times need at least two non-zero eigenvalues")
    if n_scales < 1:
        raise HKSError("n_scales must be at least 1")
    t_min = LN10x4 / float(pos.max())
    t_max = LN10x4 / float(pos.min())
    if n_scales == 1:
        return np.array([math.sqrt(t_min * t_max)])
    return np.geomspace(t_min, t_max, n_scales)


def heat_kernel_signature(
    spectrum: Spectrum, times: np.ndarray, *, normalize: str | None = None, chunk_size: int = 65536
) -> np.ndarray:
    """HKS of every point at every time.

    Parameters
    ----------
    spectrum : Spectrum
    times : ndarray of shape (n_times,)
    normalize : {None, "heat_trace"}
        ``"heat_trace"`` divides each column by the heat trace
        ``sum_i exp(-lambda_i t)`` (Sun et al.'s scaling), which makes the scales
        comparable with each other.
    chunk_size : int
        Points per block: bounds the temporary (chunk, k) array for large clouds.

    Returns
    -------
    signature : ndarray of shape (n_points, n_times)
    """
    t = np.asarray(times, dtype=np.float64).ravel()
    if t.size == 0 or not np.all(np.isfinite(t)) or np.any(t <= 0):
        raise HKSError("times must be finite and positive")
    lam = spectrum.eigenvalues
    decay = np.exp(-np.outer(lam, t))  # (k, T)
    phi = spectrum.eigenvectors
    n = phi.shape[0]
    out = np.empty((n, t.size))
    for s in range(0, n, chunk_size):
        block = phi[s : s + chunk_size]
        out[s : s + chunk_size] = (block * block) @ decay
    if normalize == "heat_trace":
        out /= decay.sum(axis=0)[None, :]
    elif normalize is not None:
        raise HKSError(f"unknown normalize {normalize!r}; use heat_trace or None")
    return out


def scale_invariant_signature(
    spectrum: Spectrum,
    *,
    log2_t_min: float = -24.0,
    log2_t_max: float = 24.0,
    step: float = 0.125,
    n_frequencies: int = 32,
) -> np.ndarray:
    """Scale-invariant HKS (Bronstein & Kokkinos 2010).

    Scaling a shape by ``b`` maps ``h_t`` to ``b^-2 h_(t / b^2)``: on the grid
    ``t = 2^tau`` that is a multiplication and a shift of tau.  The derivative of
    ``log h`` along tau removes the factor, and the magnitude of its Fourier
    transform removes the shift.  The tau window is absolute and wide (2^-24 to
    2^24 in the cloud's units) so that a part scanned in millimetres and the same
    part in metres both fall inside it; outside its modes' range ``log h`` is flat
    and contributes nothing.

    Returns
    -------
    descriptor : ndarray of shape (n_points, n_frequencies)
    """
    if not log2_t_max > log2_t_min or step <= 0:
        raise HKSError("need log2_t_min < log2_t_max and a positive step")
    tau = np.arange(log2_t_min, log2_t_max + step / 2, step)
    h = heat_kernel_signature(spectrum, np.exp2(tau))
    logh = np.log(np.maximum(h, np.finfo(np.float64).tiny))
    dlog = np.diff(logh, axis=1)
    spec = np.abs(np.fft.rfft(dlog, axis=1))
    return spec[:, :n_frequencies]
