"""The second side of a partial match: the model surface a scan should have seen.

:attr:`hks.registration.Registration.support_residual` asks whether the scan lies
on the model; a model *larger* than the scanned part (another variant of the
same family, every dimension 10-30 % larger) passes that test as well as the
right one, since a view of the smaller part lies on the larger one.  What tells
them apart is the surface the scanner would have seen on the larger model but
that the scan does not have.

:func:`visible_surface`, under the registered pose:

1. **View directions.**  A single view is the front-facing, unoccluded part of
   the surface seen from one direction.  For each of VIEW_CANDIDATES fixed
   directions (a Fibonacci sphere), the model sample's points visible from far
   along it (Katz's hidden point removal, Open3D's, as :mod:`synthetic.scanner`
   makes views) are found; a direction is scored by the fraction of the scan it
   sees (scan points near a visible model point) minus the fraction of what it
   sees that the scan misses.  The best one is kept, and a second one joins it
   when their union scores higher (a scan merged from two views).  A complete
   scan explains every model point, whatever the directions.
2. **Unexplained visible surface.**  The visible model points farther than the
   gate from every scan point, and the RMS over all visible model points of
   their point-to-plane distance to the scan (the scan's PCA normals), an
   unexplained one counting the gate: :attr:`Visibility.rms`, in the units of
   the support residual.

:func:`two_sided_distance` combines the two sides as one RMS (see there).  The
directions are fixed and HPR and KD-trees are deterministic: the same scan,
model and pose give the same score bit for bit.  What a model shows from each
direction does not depend on the scan or the pose (:func:`model_views`): the
worker stores it with the model's part-index entry, and it is kept for the last
VISIBILITY_CACHE models otherwise (HPR is nearly all of the ~50 ms a model costs
without it).
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .neighbors import neighborhood_pca

#: view directions tried (a Fibonacci sphere: about 37 degrees apart, and a view's
#: visible set changes little within that)
VIEW_CANDIDATES = 32
#: model sample points the visibility is computed on (a prefix of the stored
#: farthest-point sample: uniform on the surface; HPR costs ~1.5 ms on 512 points)
VISIBILITY_POINTS = 512
#: at most this many directions are combined (the union of two views)
MAX_VIEWS = 2
#: a second direction joins only if it raises the score by this much (a single view
#: would otherwise take a neighbouring direction for the little it adds)
SECOND_VIEW_GAIN = 0.05
#: Katz et al.'s spherical-flip radius and the camera distance, in model diagonals
#: (as :func:`synthetic.scanner.visible`: far away, near-orthographic)
HPR_RADIUS = 300.0
CAMERA_DISTANCE = 3.0


@dataclass(frozen=True)
class Visibility:
    """What the scan should have seen of a model under a pose.

    Attributes
    ----------
    directions : ndarray of shape (k, 3)
        The view directions found (model frame, unit; 1 or 2 of them).
    visible : int
        Model sample points visible from them.
    coverage : float
        Fraction of the scan's points (those on the model) that the directions see.
    unseen : float
        Fraction of the visible model points with no scan point within the gate:
        the unexplained visible surface.
    rms : float
        RMS over the visible model points of the point-to-plane distance to the
        scan, an unexplained point counting the gate, in the caller's unit.
    """

    directions: np.ndarray
    visible: int
    coverage: float
    unseen: float
    rms: float


def view_candidates(n: int = VIEW_CANDIDATES) -> np.ndarray:
    """``n`` unit directions spread evenly on the sphere (Fibonacci lattice), fixed."""
    k = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


#: models whose visibility from the candidate directions is kept (it depends on the
#: model's sample alone, not on the scan or the pose: a model shortlisted again
#: costs nothing; 512 x 32 booleans, ~16 kB each)
VISIBILITY_CACHE = 1024
_visibility_cache: OrderedDict[bytes, np.ndarray] = OrderedDict()
_visibility_lock = threading.Lock()


#: the constants :func:`model_views` depends on (stored with a model's views:
#: :meth:`hks.part_index.IndexEntry.as_record`)
VIEW_PARAMS = (VIEW_CANDIDATES, VISIBILITY_POINTS, HPR_RADIUS, CAMERA_DISTANCE)


def model_views(model: np.ndarray) -> np.ndarray:
    """What a model shows from each candidate direction: boolean (VIEW_CANDIDATES,
    points), which of the first VISIBILITY_POINTS points of its sample HPR sees
    from far along each (read-only).  It depends on the sample alone: the worker
    stores it with the model's part-index entry, and :func:`visible_surface` takes
    it (``views``) instead of computing it (~35 ms CPU a model, nearly all of
    the call)."""
    M = np.ascontiguousarray(np.asarray(model, dtype=np.float64)[:VISIBILITY_POINTS])
    dirs = view_candidates()
    if M.shape[0] < 4:  # visible_surface does not look (too few points for HPR's hull)
        out = np.zeros((dirs.shape[0], M.shape[0]), dtype=bool)
        out.flags.writeable = False
        return out
    return _visible_from(M, dirs)


def _visible_from(model: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Boolean (directions, points): which model points HPR sees from far along each
    (read-only; kept for the VISIBILITY_CACHE last models, keyed by their bytes)."""
    key = hashlib.blake2b(model.tobytes() + directions.tobytes(), digest_size=16).digest()
    with _visibility_lock:
        got = _visibility_cache.get(key)
        if got is not None:
            _visibility_cache.move_to_end(key)
            return got
    out = _hidden_point_removal(model, directions)
    out.flags.writeable = False
    with _visibility_lock:
        _visibility_cache[key] = out
        while len(_visibility_cache) > VISIBILITY_CACHE:
            _visibility_cache.popitem(last=False)
    return out


def _hidden_point_removal(model: np.ndarray, directions: np.ndarray) -> np.ndarray:
    import open3d as o3d  # as hks.part_index: only partial matching needs it

    c = model.mean(axis=0)
    diag = float(np.linalg.norm(np.ptp(model, axis=0))) or 1.0
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(model, dtype=np.float64)))
    out = np.zeros((directions.shape[0], model.shape[0]), dtype=bool)
    for i, d in enumerate(directions):
        camera = c + CAMERA_DISTANCE * diag * d
        _, idx = pc.hidden_point_removal(camera.tolist(), HPR_RADIUS * diag)
        out[i, np.asarray(idx, dtype=np.int64)] = True
    return out


def visible_surface(
    scan: np.ndarray,
    model: np.ndarray,
    gate: float,
    *,
    unit: float = 1.0,
    rms: bool = True,
    views: np.ndarray | None = None,
) -> Visibility:
    """The model surface visible from the scan's view direction(s), and how much of
    it the scan explains.

    Parameters
    ----------
    scan : ndarray of shape (n, 3)
        The scan's points in the model's frame (after the registered pose).
    model : ndarray of shape (m, 3)
        The model's farthest-point sample (its first VISIBILITY_POINTS are used).
    gate : float
        A scan point within ``gate`` of a model point explains it (the gate of the
        support residual: two sample spacings).
    unit : float
        :attr:`Visibility.rms` is divided by it (the scan's sample spacing, as the
        support residual).
    rms : bool
        False: :attr:`Visibility.rms` is not computed (nan; the scan's normals cost
        half of a call whose model visibility is cached): the coarse check
        (:func:`hks.partial.coarse_check`) reads ``unseen`` only, the same with or
        without it.
    views : ndarray, optional
        :func:`model_views` of ``model`` when the caller has it (stored with the
        model's index entry): the same as computing it.
    """
    M = np.ascontiguousarray(np.asarray(model, dtype=np.float64)[:VISIBILITY_POINTS])
    S = np.asarray(scan, dtype=np.float64)
    if S.shape[0] < 4 or M.shape[0] < 4 or not gate > 0:
        return Visibility(np.zeros((0, 3)), 0, 0.0, 1.0, gate / unit if rms else math.nan)
    stree = cKDTree(S)
    dm, jm = stree.query(M)  # each model point's nearest scan point
    explained = dm <= gate
    ds, js = cKDTree(M).query(S)  # each scan point's nearest model point
    on = ds <= gate
    n_on = max(int(on.sum()), 1)
    dirs = view_candidates()
    if views is None:
        V = _visible_from(M, dirs)
    elif views.shape != (dirs.shape[0], M.shape[0]):
        raise ValueError(f"views of shape {views.shape}, the model shows {M.shape[0]} points")
    else:
        V = views
    # a scan point is seen from a direction when the model point it lies on is
    seen = V[:, js] & on[None]

    def scores(vis: np.ndarray, sees: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Score, coverage and miss of each row (a direction, or a union of them):
        the fraction of the scan it sees minus the fraction of what it sees that
        the scan misses."""
        cov = sees.sum(axis=1) / n_on
        nv = vis.sum(axis=1)
        missed = (vis & ~explained[None]).sum(axis=1)
        miss = np.divide(missed, nv, out=np.ones(nv.shape[0]), where=nv > 0)
        return cov - miss, cov, miss

    # the first of the best (np.argmax: the lowest index among equals)
    sc, cov, miss = scores(V, seen)
    first = int(np.argmax(sc))
    chosen = [first]
    best = (float(sc[first]), float(cov[first]), float(miss[first]))
    vis, sees = V[first], seen[first]
    while len(chosen) < MAX_VIEWS:
        sc, cov, miss = scores(vis[None] | V, sees[None] | seen)
        sc[chosen] = -np.inf
        i2 = int(np.argmax(sc))
        if sc[i2] < best[0] + SECOND_VIEW_GAIN:
            break
        chosen.append(i2)
        best = (float(sc[i2]), float(cov[i2]), float(miss[i2]))
        vis, sees = vis | V[i2], sees | seen[i2]
    idx = np.flatnonzero(vis)
    if not rms:
        return Visibility(
            dirs[chosen], int(idx.size), best[1], best[2] if idx.size else 1.0, math.nan
        )
    if idx.size == 0:
        return Visibility(dirs[chosen], 0, best[1], 1.0, gate / unit)
    # point-to-plane distance of the visible model points to the scan
    k = min(12, S.shape[0] - 1)
    _, nb = stree.query(S, k=k + 1)
    normals = neighborhood_pca(S, nb)[1][:, :, 0]
    j = jm[idx]
    plane = np.abs(np.einsum("ij,ij->i", normals[j], M[idx] - S[j]))
    err = np.where(explained[idx], plane, gate)
    return Visibility(
        directions=dirs[chosen],
        visible=int(idx.size),
        coverage=best[1],
        unseen=best[2],
        rms=float(np.sqrt(np.mean(err**2))) / unit,
    )


def two_sided_distance(support_residual: float, visibility: Visibility | None) -> float:
    """The distance that ranks candidate models: one RMS over both sides.

    ``sqrt((support_residual^2 + visibility.rms^2) / 2)``: the scan on the model
    (every scan point, an off-model one counting the gate) and the visible model
    in the scan (every visible model point, an unexplained one counting the gate),
    each side weighted equally, both in scan sample spacings.  A right model
    scores about its noise on both sides; a larger variant of it scores as well on
    the first and loses on the second.  Without a visibility (no pose), the
    support residual alone.
    """
    if visibility is None or not math.isfinite(support_residual):
        return support_residual
    return math.sqrt((support_residual**2 + visibility.rms**2) / 2.0)
