"""Scans in pieces: the rule for the small connected components of a cloud.

A single-view scan is rarely one piece: occlusion edges, holes and grazing
angles cut it into a main part and islands of a few dozen points, and flying
pixels add specks.  The Laplacian sees each piece as its own surface (one zero
eigenvalue each), and the tiny ones are what breaks the numerics: an island of
6-9 points carries more reduced-basis functions than it has points, so the
reduced mass matrix is singular, CHOLMOD refuses it and the fallback returns
eigenvalues of -1e-4 with residuals of order 1 (measured on
tests/data/single-view-calibration-cube.npy: 10 components of 12924, 96, 56,
40, 33, 28, 16, 9, 8 and 6 points).  Even where they solve, an island's HKS is
``1 / its area`` at large t, hundreds of times the part's, and its "features"
are the island itself.

The rule (documented in the README): components of the operator's graph (points
coupled by the heat kernel) with fewer than ``max(min_points, min_fraction *
n)`` points are dropped from the analysis with a warning; they are reported
(count, sizes) in the diagnostics, and ``input_map`` maps each of their input
points to the nearest analysed point, like any other dropped point.  Dropping
the components below 10 points was already enough for a sane spectrum on the
cube above; the defaults (50 points, 1 %) also drop the flying-pixel clusters
and islands whose HKS would dominate every normalisation.  ``keep="largest"``
keeps only the largest component (a part on a fixture, scanned with clutter).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

KeepParts = Literal["all", "largest"]

MIN_COMPONENT_POINTS = 50
MIN_COMPONENT_FRACTION = 0.01


@dataclass(frozen=True)
class ComponentRule:
    """Which connected components of a cloud are analysed.

    Attributes
    ----------
    keep : ndarray of shape (n,), bool
        Points of the kept components.
    sizes : ndarray of shape (c,), int64
        Size of every component, largest first.
    dropped_sizes : ndarray of shape (d,), int64
        Sizes of the dropped components, largest first.
    threshold : int
        Components with fewer points than this were dropped.
    """

    keep: np.ndarray
    sizes: np.ndarray
    dropped_sizes: np.ndarray
    threshold: int

    @property
    def n_dropped_points(self) -> int:
        return int(self.dropped_sizes.sum())

    def warning(self) -> str | None:
        """The sentence for the user, or None when nothing was dropped."""
        if self.dropped_sizes.size == 0:
            return None
        shown = ", ".join(str(int(s)) for s in self.dropped_sizes[:8])
        more = ", ..." if self.dropped_sizes.size > 8 else ""
        return (
            f"dropped {self.dropped_sizes.size} small connected component"
            f"{'s' if self.dropped_sizes.size != 1 else ''} ({self.n_dropped_points} points: "
            f"{shown}{more}) below {self.threshold} points from the analysis; "
            "input_map maps their points to the nearest analysed point"
        )

    def as_dict(self) -> dict[str, object]:
        return {
            "n_components": int(self.sizes.size),
            "sizes": [int(s) for s in self.sizes[:32]],
            "n_dropped": int(self.dropped_sizes.size),
            "n_dropped_points": self.n_dropped_points,
            "threshold": int(self.threshold),
        }


def component_labels(L: sparse.spmatrix) -> np.ndarray:
    """Connected component of every point in the graph of ``L``'s non-zeros.

    Labels are renumbered by decreasing size, ties by the lowest point index,
    so they do not depend on the graph library's traversal order.
    """
    A = sparse.csr_matrix(L)
    _, lab = csgraph.connected_components(A != 0, directed=False)
    sizes = np.bincount(lab)
    first = np.full(sizes.size, lab.size, dtype=np.int64)
    np.minimum.at(first, lab, np.arange(lab.size))
    order = np.lexsort((first, -sizes))
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return np.asarray(rank[lab], dtype=np.int64)


def component_rule(
    L: sparse.spmatrix,
    *,
    min_points: int = MIN_COMPONENT_POINTS,
    min_fraction: float = MIN_COMPONENT_FRACTION,
    keep: KeepParts = "all",
) -> ComponentRule:
    """Apply the rule of this module to the operator ``L`` of a cloud.

    The largest component is always kept (ties: the one with the lowest point
    index), so the result is never empty.
    """
    if keep not in ("all", "largest"):
        raise ValueError(f"keep must be 'all' or 'largest', got {keep!r}")
    lab = component_labels(L)
    sizes = np.bincount(lab).astype(np.int64)
    n = int(lab.size)
    threshold = max(int(min_points), int(np.ceil(float(min_fraction) * n)))
    kept_components = sizes >= threshold
    if keep == "largest":
        kept_components[:] = False
    kept_components[0] = True
    return ComponentRule(
        keep=np.asarray(kept_components[lab]),
        sizes=sizes,
        dropped_sizes=sizes[~kept_components],
        threshold=threshold if keep == "all" else int(sizes[0]),
    )
