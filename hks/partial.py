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
import os
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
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
from .part_index import (
    CoarsePose,
    IndexEntry,
    PartIndex,
    coarse_poses,
    model_entry,
    query_entry,
)
from .registration import Registration, _no_correspondences, register, search_around
from .visibility import Visibility, two_sided_distance, visible_surface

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


#: library clouds shortlisted by the index's vote for a partial query
VOTED = 24
#: of those, registered (the best by :func:`coarse_check`): ~0.1 s CPU each,
#: 0.15 s with the search around its pose (0.22 s before the ICP stepped its poses
#: together; 1,000 clouds, bench/scans.py's 28 queries, a busy 2-core machine).
#: The vote ranked the right part within the first 4 for 28 of 28 single views of
#: the 14 parts of bench/scans.py.  At 1,000 clouds (issue 14, every voted cloud
#: registered once and the policies replayed on those registrations: the 28 queries
#: of ``bench/scans.py --quick --points 2500 --query-every 2`` and the 42 single
#: views of bench/vote_recall.py, README "Candidate counts"), with all 24 checked:
#: the right part first for 23 / 25 of them with 4 registered, 23 / 27 with 5,
#: 24 / 27 with 6, 23 / 27 with 8 (an l-bracket variant then registered, and
#: ranked above the bracket's metre scan)
VERIFIED = 6
#: of the voted, checked coarsely before registering (:func:`coarse_check`, about
#: 0.01 s CPU each with the model's views read from its index entry, 0.02 s
#: before the coarse poses kept the scan's side and 0.05 s more where a model's
#: views were made in the query): all of them.  At 1,000 clouds the right part was
#: voted 13th-23rd for a gear single view, a gear metre scan and a slotted plate's
#: table scan (~125 variants of each family outvote it: the vote is local shape);
#: checking only the first 12 (before issue 14's candidate counts) never registered
#: it.  Replayed on the same registrations (see VERIFIED), 4 registered: the first
#: 12 checked put the part first for 21 of the 28 bench/scans.py queries and 24 of
#: the 42 bench/vote_recall.py views, all 24 checked 23 and 25
CHECKED = VOTED
#: threads registering the verified clouds of one query (each cloud's numbers are its
#: own: the hits and poses do not depend on it; 28 queries at 1,000 clouds under load
#: 11-16: wall p50 / p95 4.2 / 7.9 s in one thread, 3.4 / 5.9 s in two)
VERIFY_THREADS = min(VERIFIED, os.cpu_count() or 1)


@dataclass(frozen=True)
class CoarseCheck:
    """A shortlisted cloud's cheap geometric check (:func:`coarse_check`).

    ``poses``: the coarse poses (:func:`hks.part_index.coarse_poses`, best first;
    the registration's starts); ``overlap``: the best one's; ``unseen``: the
    visible model surface the scan leaves unexplained under it
    (:attr:`hks.visibility.Visibility.unseen`; 1 without a pose); ``score``:
    ``votes * overlap * (1 - unseen)``, what orders the shortlist."""

    poses: list[CoarsePose]
    overlap: float
    unseen: float
    score: float


def coarse_check(query: IndexEntry, model: IndexEntry, votes: float) -> CoarseCheck:
    """Re-rank a voted cloud before registering: its votes times both sides of the
    match under its best coarse pose, the fraction of the scan's keypoints on the
    model (``overlap``) and of the model surface visible from the scan's view
    that the scan explains (``1 - unseen``, :func:`hks.visibility.visible_surface`
    on the stored samples, the gate of :func:`model_visibility`).

    The vote is local shape only: at 1,000 clouds a thin gear outvoted a slotted
    plate's and a flange's own part for most of their keypoints, and l-bracket
    variants a hex nut's; a scan of one part does not lie on another family's
    surface, nor explain all of a larger variant's.  Measured by
    ``bench/vote_recall.py`` (42 single views of the 14 judged parts against the
    1,000-cloud library of ``bench/scans.py``): the right part among the 4
    registered for 19 by votes, 25 by this score (first 9 -> 13; among the 24
    voted for 35 either way); at 14 clouds 42 of 42 both ways.  With the
    mutual vote (:meth:`hks.part_index.PartIndex.votes`) 27 by votes, 29
    checking the first 12, 32 checking all 24 (first 19 / 22 / 23).  The l-bracket's
    three views lose 1-2 places each to its variants (a coarse pose is a few
    sample spacings off, and a longer variant explains a view nearly as well
    under it).
    The previous session's second rank by votes times ``overlap`` alone did no
    better than the votes (README, "The vote since")."""
    poses = coarse_poses(query, model)
    if not poses:
        return CoarseCheck([], 0.0, 1.0, 0.0)
    best = poses[0]
    X = query.sample @ best.rotation.T + best.translation
    unit = _positive(query.sample_spacing, 1.0)
    gate = 2.0 * max(_positive(model.sample_spacing, unit), unit)
    unseen = visible_surface(
        X, model.sample, gate, unit=unit, rms=False, views=model.views()
    ).unseen
    return CoarseCheck(poses, best.overlap, unseen, votes * best.overlap * (1.0 - unseen))


@dataclass(frozen=True)
class Identification:
    """One ranked library cloud of :func:`identify`.

    ``registration`` is None for a cloud that was shortlisted but not registered
    (it follows the registered ones, by ``coarse_score``); so is ``visibility``.
    """

    key: str
    votes: float
    registration: Registration | None
    visibility: Visibility | None = None
    #: :attr:`CoarseCheck.score`, which ordered the shortlist
    coarse_score: float = 0.0

    @property
    def distance(self) -> float:
        """:func:`match_distance`: the two-sided RMS of the registration and the
        visible model surface (``inf`` when not registered)."""
        if self.registration is None:
            return math.inf
        return two_sided_distance(self.registration.support_residual, self.visibility)


def model_visibility(
    partial: FeatureSet,
    full: FeatureSet,
    registration: Registration,
    views: np.ndarray | None = None,
) -> Visibility | None:
    """:func:`hks.visibility.visible_surface` of a model under a registration: the
    scan's sample moved by the pose, the gate and unit of the support residual
    (two of the coarser sample spacing; the scan's sample spacing).  None when no
    pose was found.  ``views``: the model's :func:`hks.visibility.model_views`
    when the caller has them (its index entry)."""
    if not math.isfinite(registration.support_residual) or partial.sample.shape[0] == 0:
        return None
    sp_full = _positive(full.sample_spacing, 1.0)
    unit = _positive(partial.sample_spacing, sp_full)
    X = partial.sample @ registration.rotation.T + registration.translation
    return visible_surface(X, full.sample, 2.0 * max(sp_full, unit), unit=unit, views=views)


def match_distance(
    partial: FeatureSet, full: FeatureSet, registration: Registration
) -> tuple[float, Visibility | None]:
    """What ranks a registered model for a scan, and the visibility it used:
    :func:`hks.visibility.two_sided_distance` of the support residual (the scan on
    the model) and the model surface visible from the scan's view direction(s)
    that the scan explains.  A larger variant of the scanned part holds the scan
    as well as the part does (the first side) but shows surface the scan lacks
    (the second)."""
    vis = model_visibility(partial, full, registration)
    return two_sided_distance(registration.support_residual, vis), vis


def _positive(x: float, fallback: float) -> float:
    return float(x) if math.isfinite(x) and x > 0 else float(fallback)


def identify(
    partial: FeatureSet,
    index: PartIndex,
    features: Callable[[str], FeatureSet],
    *,
    exclude: Iterable[str] = (),
    voted: int = VOTED,
    verified: int = VERIFIED,
    checked: int = CHECKED,
    points: np.ndarray | None = None,
    query: IndexEntry | None = None,
) -> list[Identification]:
    """Which library clouds is a (partial) scan a piece of, best first.

    1. The scan's local shape descriptors vote in the shared index
       (:meth:`hks.part_index.PartIndex.shortlist`): the ``voted`` best clouds.
    2. The ``checked`` best-voted are posed coarsely
       (:func:`hks.part_index.coarse_poses`, a few ms) and checked under that
       pose (:func:`coarse_check`: votes times the scan on the model and the
       visible model in the scan); they go first in that order, the other voted
       follow by votes.
    3. The ``verified`` best by that check are registered
       (:func:`hks.registration.register`, the coarse poses among its starts,
       then :func:`hks.registration.search_around` next to that pose; the clouds
       in :data:`VERIFY_THREADS` threads), then ranked by :func:`match_distance`:
       how well *all* of the scan lies on the model
       (:attr:`Registration.support_residual`) and how much of the model surface
       visible from the scan's view direction the scan explains
       (:mod:`hks.visibility`).

    Parameters
    ----------
    partial : FeatureSet
    index : PartIndex
    features : callable
        The feature set of a library key (the clouds registered).
    exclude : keys left out (the scan itself when it is in the library)
    voted, verified, checked : int
        Shortlisted, registered, checked coarsely (at least ``verified``).
    points : ndarray of shape (n, 3), optional
        The scan's analysed cloud, for its descriptors (see
        :func:`hks.part_index.model_entry`); the index's entries should be made
        the same way.
    query : IndexEntry, optional
        The scan's query entry when the caller has it
        (:func:`hks.part_index.query_entry_of` its stored model entry): the same
        as ``query_entry(partial, points)``, which is computed without it.

    Returns
    -------
    list of Identification
        The registered clouds by ``distance`` (ties by key), then the other
        shortlisted ones by ``coarse_score`` (ties by votes; the unchecked, with
        score 0, by votes); clouds without a vote are not listed.
    """
    q = query_entry(partial, points) if query is None else query
    short = index.shortlist(q, voted, exclude=exclude)
    n_checked = min(max(int(checked), int(verified), 0), len(short))
    checks = [coarse_check(q, index.entry(key), v) for key, v in short[:n_checked]]
    # the cheap check orders the first n_checked of the shortlist (ties by the
    # vote's order); the rest follow by votes
    order = sorted(range(n_checked), key=lambda i: (-checks[i].score, i))
    order += list(range(n_checked, len(short)))

    def verify(i: int) -> Identification:
        key, v = short[i]
        starts = [(c.rotation, c.translation) for c in checks[i].poses]
        model = features(key)
        # before ranking: a right part left in a trimmed-ICP minimum with part
        # of the scan off it loses to a wrong one (a single view of an
        # L-bracket: support residual 0.97 at the minimum, 0.16 after the
        # search, against 0.15 on a longer bracket; tests/core/test_visibility.py)
        reg = search_around(partial, model, register(partial, model, starts=starts))
        # the entry's views, which the coarse check read, when the entry was made
        # from this feature set (its sample: always, for the worker's entries)
        entry = index.entry(key)
        same = entry.sample.shape == model.sample.shape and np.array_equal(
            entry.sample, model.sample
        )
        vis = model_visibility(partial, model, reg, entry.views() if same else None)
        return Identification(key, v, reg, vis, checks[i].score)

    posed = order[: max(int(verified), 0)]
    threads = min(VERIFY_THREADS, len(posed))
    if threads > 1:
        # each registered cloud's numbers are its own (no shared state but the
        # locked caches): the same hits and poses, bit for bit, in any order
        with ThreadPoolExecutor(threads) as pool:
            out = list(pool.map(verify, posed))
    else:
        out = [verify(i) for i in posed]
    out += [
        Identification(
            short[i][0], short[i][1], None, None, checks[i].score if i < n_checked else 0.0
        )
        for i in order[len(posed) :]
    ]
    head = sorted(out[:verified], key=lambda h: (h.distance, h.key))
    return head + out[verified:]


def rank_partial(
    partial: FeatureSet, library: Sequence[FeatureSet], *, shortlist: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Rank complete models for a (partial) scan, best first.

    Parameters
    ----------
    partial : FeatureSet
    library : sequence of FeatureSet
    shortlist : int, optional
        Register only against the ``shortlist`` models :func:`identify` shortlists
        (the others follow with distance ``inf``); default all.  Registration and
        the search around its pose cost ~0.15 s CPU a pair.

    Returns
    -------
    order : ndarray of shape (m,), int64
        Library indices, nearest first (ties by index).
    distances : ndarray of shape (m,)
        :func:`match_distance` in that order.
    """
    order, dist, _ = rank_partial_poses(partial, library, shortlist=shortlist)
    return order, dist


def rank_partial_poses(
    partial: FeatureSet, library: Sequence[FeatureSet], *, shortlist: int | None = None
) -> tuple[np.ndarray, np.ndarray, list[Registration | None]]:
    """:func:`rank_partial` with the registration of every ranked model.

    With ``shortlist``, :func:`identify` over an index of ``library`` (built here:
    a service keeps one); without, every model is registered.

    Returns
    -------
    order, distances : as :func:`rank_partial`
    registrations : list of Registration or None
        In ``order``: the pose mapping the scan onto that model (analysed-cloud
        frames), its residual and overlap; None for a model not registered.
    """
    m = len(library)
    d = np.full(m, np.inf)
    regs: dict[int, Registration] = {}
    if shortlist is not None and shortlist < m:
        keys = [f"{i:09d}" for i in range(m)]
        index = PartIndex({k: model_entry(f) for k, f in zip(keys, library, strict=True)})
        n = max(int(shortlist), 0)
        for h in identify(
            partial, index, lambda k: library[int(k)], voted=max(n, VOTED), verified=n
        ):
            if h.registration is not None:
                regs[int(h.key)] = h.registration
                d[int(h.key)] = h.distance
    else:
        for i in range(m):
            regs[i] = search_around(partial, library[i], register(partial, library[i]))
            d[i] = match_distance(partial, library[i], regs[i])[0]
    order = np.lexsort((np.arange(m), d)).astype(np.int64)
    return order, d[order], [regs.get(int(i)) for i in order]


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
