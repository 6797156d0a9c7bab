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

Several parts in one scan (two parts on the table, a part and a piece broken off
it): ``keep="separate"`` makes each component of at least ``max(MIN_PART_POINTS,
MIN_PART_FRACTION * n)`` points a part of its own (:func:`split_parts`), which the
service analyses as a cloud of its own; smaller components are dropped like
fragments.  Components are those of the heat kernel's graph: two parts closer than
its reach (a few point spacings) are one component, one part.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

#: what a scan's connected components become (``AnalysisParams.keep_parts``): all of
#: those above the fragment size analysed together, the largest only, or each part
#: above the part size a cloud of its own (:func:`split_parts`)
KeepParts = Literal["all", "largest", "separate"]
KeepComponents = Literal["all", "largest"]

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
    keep: KeepComponents = "all",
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


#: with ``keep_parts="separate"`` a connected component is a part of its own when it
#: has at least ``max(min_part_points, min_part_fraction * n)`` points; the smaller ones
#: are dropped like fragments.  500 points: a part needs more points than eigenpairs
#: (100 by default) for a spectrum, and far more for a descriptor worth matching
MIN_PART_POINTS = 500
MIN_PART_FRACTION = 0.02
#: at most this many parts of one scan (the largest); the rest are dropped, with a warning
MAX_PARTS = 32


@dataclass(frozen=True)
class PartSplit:
    """A scan split into parts: its connected components above a size.

    Attributes
    ----------
    labels : ndarray of shape (n,), int64
        The part of every point (0 the largest, by decreasing size, ties by the
        lowest point index), -1 for points of no part.
    sizes : ndarray of shape (p,), int64
        Points of each part, largest first (``p >= 1``).
    dropped_sizes : ndarray of shape (d,), int64
        Sizes of the components that are no part, largest first.
    threshold : int
        Components with fewer points than this are no part.
    capped : int
        Components above the threshold left out by ``MAX_PARTS``.
    """

    labels: np.ndarray
    sizes: np.ndarray
    dropped_sizes: np.ndarray
    threshold: int
    capped: int = 0

    @property
    def n_parts(self) -> int:
        return int(self.sizes.size)

    def warnings(self) -> list[str]:
        out = []
        if self.capped:
            out.append(
                f"the scan has {self.n_parts + self.capped} components above {self.threshold} "
                f"points: only the {self.n_parts} largest became parts (at most {MAX_PARTS})"
            )
        small = self.dropped_sizes.size - self.capped
        if small > 0:
            shown = ", ".join(str(int(s)) for s in self.dropped_sizes[self.capped :][:8])
            more = ", ..." if small > 8 else ""
            out.append(
                f"{small} connected component{'s' if small != 1 else ''} below {self.threshold}"
                f" points ({shown}{more}) made no part"
            )
        return out

    def as_dict(self) -> dict[str, object]:
        return {
            "n_parts": self.n_parts,
            "sizes": [int(s) for s in self.sizes],
            "n_dropped": int(self.dropped_sizes.size),
            "n_dropped_points": int(self.dropped_sizes.sum()),
            "dropped_sizes": [int(s) for s in self.dropped_sizes[:32]],
            "threshold": int(self.threshold),
        }


def split_parts(
    L: sparse.spmatrix,
    *,
    min_points: int = MIN_PART_POINTS,
    min_fraction: float = MIN_PART_FRACTION,
    max_parts: int = MAX_PARTS,
) -> PartSplit:
    """The parts of the cloud of operator ``L``: its components (:func:`component_labels`,
    the same graph as the fragment rule) with at least ``max(min_points, min_fraction *
    n)`` points, at most ``max_parts`` of them.  The largest component is always a part,
    so a scan has at least one; the labels depend on the points' order and positions
    only (the same scan gives the same parts in the same order)."""
    lab = component_labels(L)
    sizes = np.bincount(lab).astype(np.int64)
    n = int(lab.size)
    threshold = max(int(min_points), int(np.ceil(float(min_fraction) * n)))
    n_above = max(1, int(np.count_nonzero(sizes >= threshold)))
    n_parts = min(n_above, max(1, int(max_parts)))
    labels = np.where(lab < n_parts, lab, -1).astype(np.int64)
    return PartSplit(
        labels=labels,
        sizes=sizes[:n_parts],
        dropped_sizes=sizes[n_parts:],
        threshold=threshold,
        capped=n_above - n_parts,
    )
