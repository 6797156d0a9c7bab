"""Persistence-based segmentation of a function on the neighbour graph.

ToMATo-style mode seeking (Chazal, Guibas, Oudot & Skraba 2013), as used on
the HKS by Skraba, Ovsjanikov, Chazal & Guibas (2010): sweep the points from the
highest value down; each point joins the cluster of its highest already-swept
neighbour (a discrete gradient ascent), and when two clusters meet the younger
is absorbed only if its prominence so far is below the threshold ``tau``.  The
clusters left are the basins of the maxima whose persistence is at least
``tau``; every point gets exactly one label.

The threshold can be given absolutely, relatively to the value range, as a
number of segments, or chosen at the largest gap of the persistence diagram
(the default), which is what ToMATo recommends reading off the diagram.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from .errors import HKSError
from .persistence import (
    PersistenceDiagram,
    largest_gap_count,
    merge_sweep,
    persistence_diagram,
    smooth_on_graph,
    symmetric_graph,
)


@dataclass(frozen=True)
class Segment:
    """One segment: the basin of a persistent maximum.

    Attributes
    ----------
    label : int
        Index into ``Segmentation.segments``; 0 is the most persistent.
    seed_point : int
        Point index of the maximum the segment grew from.
    size : int
        Number of points.
    area : float
        Sum of the points' areas (equal to ``size`` when no mass was given).
    persistence : float
        Persistence of the seed maximum (``inf`` for the global maximum of each
        connected component).
    birth : float
        Value at the seed.
    """

    label: int
    seed_point: int
    size: int
    area: float
    persistence: float
    birth: float


@dataclass(frozen=True)
class Segmentation:
    """Labels of every point and the segments they name.

    Attributes
    ----------
    labels : ndarray of shape (n,), int64
        Segment label of each point, ``0 <= labels < len(segments)``.
    segments : list of Segment
        Sorted by decreasing persistence (label order).
    threshold : float
        The absolute ``tau`` used.
    diagram : PersistenceDiagram
        The full diagram the threshold was read from.
    """

    labels: np.ndarray
    segments: list[Segment]
    threshold: float
    diagram: PersistenceDiagram

    @property
    def n_segments(self) -> int:
        return len(self.segments)


def segment(
    values: np.ndarray,
    graph: np.ndarray | sparse.spmatrix,
    *,
    threshold: float | None = None,
    relative: bool = False,
    n_segments: int | None = None,
    smoothing_steps: int = 0,
    mass: np.ndarray | None = None,
) -> Segmentation:
    """Segment the points into basins of the persistent maxima of ``values``.

    Parameters
    ----------
    values : ndarray of shape (n,)
        The function, e.g. one HKS column.  To segment into regions of low
        values (e.g. the flat faces of a part at small t) pass ``-values``.
    graph : ndarray of shape (n, k) or sparse matrix of shape (n, n)
        kNN indices or adjacency; symmetrised.
    threshold : float, optional
        ToMATo's ``tau``: maxima with persistence ``>= tau`` keep their segment.
    relative : bool
        Read ``threshold`` as a fraction of the value range.
    n_segments : int, optional
        Instead of a threshold: keep this many segments (per connected component
        the essential maximum always stays, so the result may have more).
    smoothing_steps : int
        Neighbourhood averages applied before segmenting (see
        :func:`hks.persistence.smooth_on_graph`); 0 segments ``values`` as is.
    mass : ndarray of shape (n,), optional
        Point areas: weights of the smoothing and of each segment's ``area``.

    With neither ``threshold`` nor ``n_segments`` the threshold falls in the
    largest gap of the persistence diagram.

    Returns
    -------
    Segmentation
    """
    if threshold is not None and n_segments is not None:
        raise HKSError("give threshold or n_segments, not both")
    g = symmetric_graph(graph)
    v = smooth_on_graph(values, g, steps=smoothing_steps, weights=mass)
    dg = persistence_diagram(v, g)
    p = dg.persistence
    if threshold is not None:
        tau = float(threshold) * (dg.value_range if relative else 1.0)
        if not tau > 0:
            raise HKSError("threshold must be positive", threshold=threshold)
    else:
        if n_segments is not None:
            if n_segments < 1:
                raise HKSError("n_segments must be at least 1", n_segments=n_segments)
            count = min(int(n_segments), len(dg))
        else:
            count = largest_gap_count(p)
        tau = _threshold_between(p, count)
    roots, _, _ = merge_sweep(v, g, tau=tau)
    seeds = np.flatnonzero(roots == np.arange(v.shape[0]))
    # order the seeds as the diagram does (persistence, birth, index)
    row_of = {int(x): i for i, x in enumerate(dg.maxima.tolist())}
    seeds = np.array(sorted(seeds.tolist(), key=lambda x: row_of[x]), dtype=np.int64)
    label_of_root = np.full(v.shape[0], -1, dtype=np.int64)
    label_of_root[seeds] = np.arange(seeds.shape[0])
    labels = label_of_root[roots]
    w = np.ones(v.shape[0]) if mass is None else np.asarray(mass, dtype=np.float64)
    sizes = np.bincount(labels, minlength=seeds.shape[0])
    areas = np.bincount(labels, weights=w, minlength=seeds.shape[0])
    segments = [
        Segment(
            label=i,
            seed_point=int(s),
            size=int(sizes[i]),
            area=float(areas[i]),
            persistence=float(p[row_of[int(s)]]),
            birth=float(v[s]),
        )
        for i, s in enumerate(seeds.tolist())
    ]
    return Segmentation(labels=labels, segments=segments, threshold=float(tau), diagram=dg)


def _threshold_between(persistence: np.ndarray, count: int) -> float:
    """A ``tau`` that keeps the ``count`` most persistent maxima and cuts the rest.

    The midpoint of the gap, so that rounding of values near either end does
    not move a maximum across the cut.
    """
    p = persistence
    if count >= p.shape[0]:
        finite = p[np.isfinite(p)]
        lowest = float(finite.min()) if finite.size else 1.0
        return max(lowest * 0.5, np.finfo(np.float64).tiny)
    hi = float(p[count - 1]) if count >= 1 else np.inf
    lo = float(p[count])
    if not np.isfinite(hi):
        return max(lo * 2.0, np.finfo(np.float64).tiny) if lo > 0 else np.finfo(np.float64).tiny
    return max(0.5 * (hi + lo), np.finfo(np.float64).tiny)
