"""Rigid registration of a partial scan onto a model (RANSAC over HKS
correspondence triangles, then trimmed point-to-plane ICP)."""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from .correspondences import Correspondences, local_descriptor_distances, pair_descriptors
from .feature_sets import FeatureSet
from .neighbors import neighborhood_pca

if TYPE_CHECKING:
    pass


# --- rigid verification of partial matches ------------------------------------------
#
# Descriptor distances alone did not separate the parts: measured on 8 families of
# engineering parts with 20-40 % cut away (bench/matching.py), the directed
# feature distance ranked the right part first for 0.34 of the scans (small-time
# HKS), 0.47 (small + spectral); dense small-time descriptors at 160-384 sample
# points did no better (0.28-0.37), nor did their distributions (<= 0.50).  The
# HKS is intrinsic, so straight sharp edges are invisible to it, and at the
# scales a cut leaves intact its per-point noise (~0.05 in log units between two
# samplings) is as large as the differences between parts.  What a partial scan
# does share exactly with its complete model is its *shape*: the HKS gives
# candidate correspondences, triples of them that preserve distances give rigid
# poses (RANSAC over triangles), and the pose under which the scan's points lie
# on the model's surface (trimmed point-to-plane ICP) decides.  A wrong part has
# no pose that makes a 60-80 % piece of another part lie on it.

REGISTRATION_KEEP = 0.8  # fraction of the scan's points scored (the rest: noise, the cut)
REGISTRATION_SOURCE = 384  # scan points used by ICP (a farthest-point prefix)
#: poses refined to convergence after the coarse ICP pass (and the best of each kind,
#: feature triangles and given starts, when not among them)
REFINED = 4
MAX_TRIANGLES = 4000


@dataclass(frozen=True)
class Registration:
    """The rigid pose under which a (partial) scan best lies on a model, and its quality.

    Attributes
    ----------
    rotation : ndarray of shape (3, 3)
    translation : ndarray of shape (3,)
        ``x_model = rotation @ x_scan + translation`` (analysed-cloud frames).
    residual : float
        Trimmed RMS point-to-plane distance of the scan's sample to the model's,
        over the best REGISTRATION_KEEP of the points, in units of the scan's
        sampling size (``inf`` when no pose was found).  Near 0.3-0.5 for the
        right part with 0.3 % noise; several units for a wrong one.
    overlap : float
        Fraction of the scan's sample within two model sample spacings of the
        model after alignment.
    support_residual : float
        RMS point-to-plane distance over *all* of the scan's sample, a point off
        the model counting the gate (two sample spacings), in the same unit: what
        ranks candidate models.  The trimmed ``residual`` forgives the worst 20 %
        of the points, which is as much as an open box's inside (the ``bin`` of
        ``../shared/parts``) that a closed box of the same size lacks; this does
        not.
    inliers : int
        Scan features whose candidate match the pose confirms.
    correspondences : Correspondences
        Feature pairs (scan point index, model point index) within the matching
        tolerance after alignment, scored ``exp(-(d / tol)^2)``.
    """

    rotation: np.ndarray
    translation: np.ndarray
    residual: float
    overlap: float
    inliers: int
    correspondences: Correspondences
    support_residual: float = math.inf


def _kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched least-squares rigid maps ``R a + t ~ b`` of point sets (h, k, 3)."""
    ca, cb = A.mean(axis=1, keepdims=True), B.mean(axis=1, keepdims=True)
    Hm = np.einsum("hki,hkj->hij", A - ca, B - cb)
    U, _, Vt = np.linalg.svd(Hm)
    V = np.swapaxes(Vt, 1, 2)
    det = np.linalg.det(V @ np.swapaxes(U, 1, 2))
    D = np.broadcast_to(np.eye(3), Hm.shape).copy()
    D[:, 2, 2] = np.sign(det)
    R = V @ D @ np.swapaxes(U, 1, 2)
    t = cb[:, 0] - np.einsum("hij,hj->hi", R, ca[:, 0])
    return R, t


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (h, 3, 3) of rotation vectors (h, 3)."""
    th = np.sqrt(np.sum(w * w, axis=1))
    small = th < 1e-15
    k = w / np.where(small, 1.0, th)[:, None]
    K = np.zeros((w.shape[0], 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], (1.0 - np.cos(th))[:, None, None]
    R = np.eye(3) + s * K + c * (K @ K)
    R[small] = np.eye(3)
    return R


#: model samples whose KD-tree and PCA normals are kept: the same model is posed
#: by :func:`register` and every round of :func:`search_around` of a query, and
#: shortlisted again by the next (the normals of a 1,024-point sample: ~9 ms)
MODEL_CACHE = 256
_model_cache: OrderedDict[bytes, tuple[cKDTree, np.ndarray]] = OrderedDict()
_model_lock = threading.Lock()


def _model_surface(dst: np.ndarray) -> tuple[cKDTree, np.ndarray]:
    """KD-tree and :func:`_normals` of a model sample, kept for the MODEL_CACHE last
    (keyed by the sample's bytes: the same sample, the same arrays)."""
    key = hashlib.blake2b(np.ascontiguousarray(dst).tobytes(), digest_size=16).digest()
    with _model_lock:
        got = _model_cache.get(key)
        if got is not None:
            _model_cache.move_to_end(key)
            return got
    tree = cKDTree(dst)
    normals = _normals(dst, tree)
    normals.flags.writeable = False
    with _model_lock:
        _model_cache[key] = (tree, normals)
        while len(_model_cache) > MODEL_CACHE:
            _model_cache.popitem(last=False)
    return tree, normals


def _normals(points: np.ndarray, tree: cKDTree, k: int = 12) -> np.ndarray:
    """PCA normals over each point's ``k`` nearest neighbours and itself."""
    k = min(k, points.shape[0] - 1)
    _, nb = tree.query(points, k=k + 1)
    return neighborhood_pca(points, nb)[1][:, :, 0]


def _icp(
    src: np.ndarray,
    dst: np.ndarray,
    tree: cKDTree,
    normals: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    gate: float,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trimmed point-to-plane ICP from one pose: :func:`_icp_batch` of one."""
    Rb, tb, err = _icp_batch(src, dst, tree, normals, R[None], t[None], gate, iterations)
    return Rb[0], tb[0], err[0]


def _icp_batch(
    src: np.ndarray,
    dst: np.ndarray,
    tree: cKDTree,
    normals: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    gate: float,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trimmed point-to-plane ICP from each of ``h`` poses (R (h, 3, 3), t (h, 3));
    returns the poses and the final per-point errors (h, n).

    Each step keeps the REGISTRATION_KEEP closest pairs, linearises the rotation
    and solves the 6x6 normal equations; a pose stops when its step moves the
    points by less than 1e-4 of ``gate``.  A point farther than ``gate`` from
    every model point counts ``gate``.  The poses are independent (each row's
    numbers are those it gets alone); they are stepped together, one KD-tree
    query and one batched solve a step, because ~15 NumPy calls on 128-384
    points cost more in call overhead than in arithmetic: a search around a pose
    runs 52 of them (~6x faster together).
    """
    R = np.array(R, dtype=np.float64).reshape(-1, 3, 3)
    t = np.array(t, dtype=np.float64).reshape(-1, 3)
    n = src.shape[0]
    extent = float(np.linalg.norm(np.ptp(src, axis=0))) if n else 1.0
    keep = max(6, int(REGISTRATION_KEEP * n))
    active = np.arange(R.shape[0])
    for _ in range(iterations):
        if active.size == 0:
            break
        Ra, ta = R[active], t[active]
        X = src @ np.swapaxes(Ra, 1, 2) + ta[:, None]
        d, j = tree.query(X.reshape(-1, 3))
        d, j = d.reshape(active.size, n), j.reshape(active.size, n)
        # the kept pairs as a set (their order does not change the normal equations
        # beyond rounding): a partition, not a sort
        if keep < n:
            o = np.sort(np.argpartition(d, keep - 1, axis=1)[:, :keep], axis=1)
            rows = np.arange(active.size)[:, None]  # (take_along_axis costs twice as much)
            j, x = j[rows, o], X[rows, o]
        else:
            x = X
        nn, q = normals[j], dst[j]
        J = np.empty((*x.shape[:2], 6))
        J[..., 0] = x[..., 1] * nn[..., 2] - x[..., 2] * nn[..., 1]  # x cross n, unrolled
        J[..., 1] = x[..., 2] * nn[..., 0] - x[..., 0] * nn[..., 2]  # (np.cross costs more
        J[..., 2] = x[..., 0] * nn[..., 1] - x[..., 1] * nn[..., 0]  # than the rest)
        J[..., 3:] = nn
        r = np.sum(nn * (q - x), axis=2)
        Jt = np.swapaxes(J, 1, 2)
        A = Jt @ J + 1e-12 * np.eye(6)
        step = np.linalg.solve(A, Jt @ r[:, :, None])[:, :, 0]
        dR = _rodrigues(step[:, :3])
        R[active] = dR @ Ra
        t[active] = (dR @ ta[:, :, None])[:, :, 0] + step[:, 3:]
        moved = np.sqrt(np.sum(step[:, :3] ** 2, axis=1)) * extent + np.sqrt(
            np.sum(step[:, 3:] ** 2, axis=1)
        )
        active = active[moved >= 1e-4 * gate]
    X = src @ np.swapaxes(R, 1, 2) + t[:, None]
    d, j = tree.query(X.reshape(-1, 3))
    d, j = d.reshape(X.shape[:2]), j.reshape(X.shape[:2])
    plane = np.abs(np.sum(normals[j] * (X - dst[j]), axis=2))
    err = np.where(d <= gate, plane, gate)
    return R, t, err


def register(
    partial: FeatureSet,
    full: FeatureSet,
    *,
    candidates: int = 5,
    tolerance: float = 4.0,
    hypotheses: int = 8,
    iterations: int = 30,
    starts: Sequence[tuple[np.ndarray, np.ndarray]] = (),
) -> Registration:
    """Rigidly align a (partial) scan to a complete model through its HKS features.

    1. Candidate matches: each scan feature away from the scan boundary (all of
       them when fewer than 3 are) with its ``candidates`` nearest model features
       of the same sign in small-time HKS descriptor space.
    2. Poses: every triangle of candidate matches whose three pairwise distances
       agree within ``tolerance`` spacings (and is not degenerate) gives a rigid
       pose (Kabsch); poses are ranked by how many scan features they confirm.
    3. The ``hypotheses`` best poses are refined by trimmed point-to-plane ICP of
       the scan's sample onto the model's; the lowest residual wins.

    Parameters
    ----------
    partial, full : FeatureSet
        Made by :func:`feature_set` (they need their ``sample``).
    candidates : int
    tolerance : float
        Feature localisation tolerance in units of the larger of the two clouds'
        spacings.
    hypotheses : int
    iterations : int
        ICP steps per pose.
    starts : sequence of (rotation, translation)
        More starting poses (e.g. :func:`hks.part_index.coarse_poses`), refined
        and ranked with the feature triangles' ones.

    Returns
    -------
    Registration
        ``residual = inf`` with fewer than three features on either side.  When
        no triangle agrees (features too few or too coarse), ICP starts from the
        four principal-axes alignments instead.
    """
    none = Registration(np.eye(3), np.zeros(3), math.inf, 0.0, 0, _no_correspondences())
    if len(partial) < 3 or len(full) < 3 or partial.sample.shape[0] < 6 or full.sample.shape[0] < 6:
        return none
    A, B = pair_descriptors(partial, full, scales="small")
    D = local_descriptor_distances(A, B)
    D[partial.sign[:, None] != full.sign[None, :]] = np.inf
    # every scan feature proposes candidates, those on the cut too: a real feature
    # near the cut keeps its position even where its descriptor is perturbed, and
    # the spurious ones the cut creates only add triangles that the ICP residual
    # rejects (using only features away from the cut left too few on 5 of 32 scans)
    rows = np.arange(len(partial))
    kk = min(int(candidates), len(full))
    order = np.argsort(D[rows], axis=1, kind="stable")[:, :kk]
    ci = np.repeat(rows, kk)
    cj = order.ravel()
    ok = np.isfinite(D[ci, cj])
    ci, cj = ci[ok], cj[ok]
    # best descriptor matches first, so that the triangle cap keeps the likeliest
    first = np.argsort(D[ci, cj], kind="stable")
    ci, cj = ci[first], cj[first]
    spacing = max(
        _finite(partial.spacing, partial.sample_spacing), _finite(full.spacing, full.sample_spacing)
    )
    tol = float(tolerance) * spacing
    pa, pb = partial.xyz[ci], full.xyz[cj]
    da = np.linalg.norm(pa[:, None] - pa[None], axis=2)
    db = np.linalg.norm(pb[:, None] - pb[None], axis=2)
    cons = (
        (np.abs(da - db) < tol)
        & (ci[:, None] != ci[None])
        & (cj[:, None] != cj[None])
        & (da > 2.0 * tol)
    )
    tri = _triangles(cons, pa, 2.0 * tol * tol)
    if tri.shape[0]:
        R, t = _kabsch(pa[tri], pb[tri])
        X = np.einsum("hij,nj->hni", R, pa) + t[:, None]
        hit = np.linalg.norm(X - pb[None], axis=2) < tol
        # scan features each pose confirms: distinct rows of ci among its hits
        owner = np.zeros((ci.shape[0], len(partial)))
        owner[np.arange(ci.shape[0]), ci] = 1.0
        score = np.count_nonzero(hit.astype(np.float64) @ owner, axis=1)
    else:  # too few or too coarse features (a sphere of 300 points): principal axes
        R, t = _principal_poses(partial.sample, full.sample)
        score = np.zeros(R.shape[0], dtype=np.int64)
    best = np.argsort(-score, kind="stable")[: max(int(hypotheses), 1)]
    src = partial.sample[:REGISTRATION_SOURCE]
    few = src[: REGISTRATION_SOURCE // 3]
    dst = full.sample
    tree, normals = _model_surface(dst)
    # the gate scales with the coarser of the two samples: with the model's alone, a
    # scan registered onto a much smaller part (a 5 mm part in a library of 100 mm
    # ones) had every point capped at a tiny gate and a tiny residual: it ranked first
    gate = 2.0 * max(full.sample_spacing, _finite(partial.sample_spacing, full.sample_spacing))
    steps = max(iterations // 4, 1)
    # coarse to fine: every pose a few steps on a third of the points, the two best
    # to convergence on all of them (the same ranking at a quarter of the cost); the
    # given starts come after every triangle pose in ties
    R0 = np.concatenate(
        [R[best], np.asarray([Rs for Rs, _ in starts], dtype=np.float64).reshape(-1, 3, 3)]
    )
    t0 = np.concatenate(
        [t[best], np.asarray([ts for _, ts in starts], dtype=np.float64).reshape(-1, 3)]
    )
    ids = best.tolist() + [R.shape[0] + k for k in range(len(starts))]
    Rc, tc, err = _icp_batch(few, dst, tree, normals, R0, t0, gate, steps)
    coarse = [(_trimmed_rms(err[i]), h, Rc[i], tc[i]) for i, h in enumerate(ids)]
    coarse.sort(key=lambda c: (c[0], c[1]))
    # given starts compete with the feature triangles' poses, but a few coarse steps
    # do not rank poses reliably: the two best poses, and the two best of each kind
    # (feature triangles, given starts), are flipped, and the best of each kind is
    # refined even when the other fills the first REFINED places.  The part index's
    # 8 starts for a single view of an L-bracket (all 88-112 degrees off, lying well
    # on its flat faces) took both places of the flips, and the flip of the second
    # triangle pose, which converges to the truth, was never tried: registered 63
    # degrees off (seed 15 of tests/core/test_pose_accuracy.py).  Without starts
    # nothing changes (the two best are triangle poses).
    n_tri = R.shape[0]

    def best_of_each_kind(
        poses: list[tuple[float, int, np.ndarray, np.ndarray]], n: int
    ) -> set[int]:
        """Places of the ``n`` best poses of each kind in ``poses`` (sorted)."""
        tri = [i for i, c in enumerate(poses) if c[1] < n_tri]
        given = [i for i, c in enumerate(poses) if c[1] >= n_tri]
        return set(tri[:n] + given[:n])

    leaders = sorted(best_of_each_kind(coarse, 2) | set(range(min(2, len(coarse)))))
    # a partial view of a plate-like part also lies well on its model turned over
    # (upside down about one of its principal axes), and the feature triangles of
    # the flat faces cannot tell the two apart; the flips of the leading poses are
    # tried too (measured on single views of an L-bracket and a flange: 4 of 8
    # poses were such flips, 170-180 degrees off, before)
    flips = [(h, fl) for _, h, Rh, th in [coarse[i] for i in leaders] for fl in _flips(src, Rh, th)]
    Rf, tf, err = _icp_batch(
        few,
        dst,
        tree,
        normals,
        np.array([fl[0] for _, fl in flips]),
        np.array([fl[1] for _, fl in flips]),
        gate,
        steps,
    )
    flipped = [(_trimmed_rms(err[i]), h, Rf[i], tf[i]) for i, (h, _) in enumerate(flips)]
    coarse = sorted(coarse + flipped, key=lambda c: (c[0], c[1]))
    chosen = sorted(best_of_each_kind(coarse, 1) | set(range(min(REFINED, len(coarse)))))
    refined = [coarse[i] for i in chosen]
    # the refined poses compete on the RMS over all points (a point off the model
    # counting the gate): the trimmed one let a pose of an open box turned a quarter
    # (its inside off the model, 20 % of the points) beat the right one
    Rr, tr, err = _icp_batch(
        src,
        dst,
        tree,
        normals,
        np.array([c[2] for c in refined]),
        np.array([c[3] for c in refined]),
        gate,
        iterations,
    )
    sup = np.mean(err**2, axis=1)
    w = int(np.argmin(sup))  # the first of equals, as the loop that refined them did
    h = refined[w][1]
    found = (
        float(sup[w]),
        _trimmed_rms(err[w]),
        Rr[w],
        tr[w],
        err[w],
        int(score[h]) if h < score.shape[0] else 0,
    )
    _, res, Rb, tb, err, n_in = found
    unit = _finite(partial.sample_spacing, spacing)
    corr = _feature_correspondences(partial, full, Rb, tb, tol)
    return Registration(
        rotation=Rb,
        translation=tb,
        residual=res / unit,
        overlap=float(np.mean(err < gate)),
        inliers=n_in,
        correspondences=corr,
        support_residual=float(np.sqrt(np.mean(err**2))) / unit,
    )


#: shifts tried around a pose by :func:`search_around`, in scan sample spacings along
#: each principal axis of the scan
SHIFTS = (-6.0, -3.0, 3.0, 6.0)
#: :func:`search_around` searches only around a pose that leaves more of the scan
#: off the model than this: the registrations of the right part stuck in such a
#: minimum had overlaps 0.90-0.98; the other 35 correct hits of two runs of
#: bench/scans.py (14 and 1,000 clouds) and the other L-bracket views had 0.995-1.0
SEARCH_BELOW_OVERLAP = 0.99
#: ... or whose points lie farther from the model than this, in scan sample spacings
#: (RMS over all points): a view of an open box into its pocket and two outer walls
#: (tests/core/test_visibility.py) was registered onto the open box turned 180
#: degrees about a tilted axis, every point within the gate (overlap 1.0) at 0.61
#: spacings, where the half-turn the search tries lies at 0.26 (the box's own
#: symmetry: the truth); right poses in the tests lie at 0.15-0.26 (a bracket 0.16,
#: L-bracket views 0.16-0.2)
SEARCH_ABOVE_RESIDUAL = 0.5
#: most rounds of :func:`search_around` (each from the pose the last one found)
SEARCH_ROUNDS = 4


def search_around(
    partial: FeatureSet, full: FeatureSet, reg: Registration, *, tolerance: float = 4.0
) -> Registration:
    """The registration, or a better one found next to it when its overlap is below
    :data:`SEARCH_BELOW_OVERLAP` or its support residual above
    :data:`SEARCH_ABOVE_RESIDUAL` (a round: 52 short ICP runs stepped together, ~0.05 s
    CPU, 0.1-0.25 s wall on a busy 2-core machine): the pose
    and its three half-turns (:func:`_flips`), each also shifted by :data:`SHIFTS`
    sample spacings along each principal axis of the scan, a few ICP steps each; the
    best (RMS over all points, as :func:`register` ranks) converges, and replaces the
    pose when it lies better.  The search repeats around the new pose, at most
    :data:`SEARCH_ROUNDS` rounds, while the pose improves and still lies off by
    either threshold: a pose that is neither a half-turn nor a shift away from the truth
    gets there in steps (seed 15 of tests/core/test_pose_accuracy.py, as
    :func:`register` posed it before it flipped the best poses of each kind: 63
    degrees off, a first round turned it 179.5 degrees off (support residual 1.29 ->
    1.26), the second to the right half-turn, 0.8 degrees off (1.14), the third
    shifted it onto the truth (0.19); one round had left it turned over).

    Trimmed ICP has minima where a fifth of the scan hangs off the model: the
    trimming forgives exactly the points that would pull it back, and the
    point-to-plane terms of those on a face do not pull along it.  Measured on
    single views of the L-bracket family (tests/core/test_pose_accuracy.py): 3 of
    8 views stopped there, 4 sample spacings off the truth (support residual 1.0-1.1
    against 0.2 at the true pose), two of them also turned over; this search
    brought all three to within 0.4 degrees.  :func:`hks.partial.identify` runs it
    for each registered cloud before ranking (at 1,000 clouds, 3.4 rounds a query
    over its 4 clouds, half of them the last round that finds nothing better).  ``tolerance``: as
    :func:`register`'s, for the correspondences of a new pose.
    """
    for _ in range(SEARCH_ROUNDS):
        if (
            not math.isfinite(reg.residual)
            or (
                reg.overlap >= SEARCH_BELOW_OVERLAP
                and reg.support_residual <= SEARCH_ABOVE_RESIDUAL
            )
            or partial.sample.shape[0] < 6
            or full.sample.shape[0] < 6
        ):
            return reg
        better = _search_once(partial, full, reg, tolerance)
        if better is reg:
            return reg
        reg = better
    return reg


def _search_once(
    partial: FeatureSet, full: FeatureSet, reg: Registration, tolerance: float
) -> Registration:
    """One round of :func:`search_around`: ``reg`` itself when nothing around it lies
    better."""
    src = partial.sample[:REGISTRATION_SOURCE]
    dst = full.sample
    tree, normals = _model_surface(dst)
    gate = 2.0 * max(full.sample_spacing, _finite(partial.sample_spacing, full.sample_spacing))
    spacing = max(
        _finite(partial.spacing, partial.sample_spacing), _finite(full.spacing, full.sample_spacing)
    )
    unit = _finite(partial.sample_spacing, spacing)
    c = src.mean(axis=0)
    axes = np.linalg.eigh((src - c).T @ (src - c))[1]
    few = src[: REGISTRATION_SOURCE // 3]
    Rs, ts = [], []
    for R0, t0 in [(reg.rotation, reg.translation), *_flips(src, reg.rotation, reg.translation)]:
        shifts = [np.zeros(3)] + [R0 @ axes[:, a] * (s * unit) for a in range(3) for s in SHIFTS]
        Rs += [R0] * len(shifts)
        ts += [t0 + d for d in shifts]
    Rh, th, err = _icp_batch(few, dst, tree, normals, np.array(Rs), np.array(ts), gate, 7)
    b = int(np.argmin(np.mean(err**2, axis=1)))  # the first of equals
    Rb, tb, err = _icp(src, dst, tree, normals, Rh[b], th[b], gate, 30)
    _, _, now = _icp(src, dst, tree, normals, reg.rotation, reg.translation, gate, 0)
    if float(np.mean(err**2)) >= float(np.mean(now**2)):
        return reg
    return replace(
        reg,
        rotation=Rb,
        translation=tb,
        residual=_trimmed_rms(err) / unit,
        overlap=float(np.mean(err < gate)),
        correspondences=_feature_correspondences(partial, full, Rb, tb, tolerance * spacing),
        support_residual=float(np.sqrt(np.mean(err**2))) / unit,
    )


def _feature_correspondences(
    partial: FeatureSet, full: FeatureSet, R: np.ndarray, t: np.ndarray, tol: float
) -> Correspondences:
    """Each scan feature with its nearest same-sign model feature under the pose,
    within ``tol``, scored ``exp(-(d / tol)^2)``, best first."""
    Xf = partial.xyz @ R.T + t
    dd = np.linalg.norm(Xf[:, None] - full.xyz[None], axis=2)
    dd[partial.sign[:, None] != full.sign[None, :]] = np.inf
    j = np.argmin(dd, axis=1)
    d = dd[np.arange(len(partial)), j]
    m = d < tol
    sc = np.exp(-((d[m] / tol) ** 2))
    o = np.lexsort((partial.points[m], -sc))
    return Correspondences(
        a_index=partial.points[m][o], b_index=full.points[j[m]][o], score=sc[o], distance=d[m][o]
    )


def _flips(src: np.ndarray, R: np.ndarray, t: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The pose ``(R, t)`` composed with the three half-turns of the scan about its
    principal axes through its centroid."""
    c = src.mean(axis=0)
    axes = np.linalg.eigh((src - c).T @ (src - c))[1]
    out = []
    for k in range(3):
        a = axes[:, k]
        F = 2.0 * np.outer(a, a) - np.eye(3)  # half-turn about a
        out.append((R @ F, R @ (c - F @ c) + t))
    return out


def _principal_poses(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 4 proper rotations aligning the principal axes of two point sets, centroids
    matched: starting poses when no feature triangle agrees (exact for complete
    copies, a rough start for a partial scan)."""

    def frame(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = P.mean(axis=0)
        return c, np.linalg.eigh((P - c).T @ (P - c))[1]

    cs, Fs = frame(src)
    cd, Fd = frame(dst)
    Rs, ts = [], []
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        S = np.diag([sx, sy, sx * sy * np.linalg.det(Fd) * np.linalg.det(Fs)])
        R = Fd @ S @ Fs.T
        Rs.append(R)
        ts.append(cd - R @ cs)
    return np.asarray(Rs), np.asarray(ts)


def _trimmed_rms(err: np.ndarray) -> float:
    kept = np.sort(err)[: max(1, int(REGISTRATION_KEEP * err.shape[0]))]
    return float(np.sqrt(np.mean(kept**2)))


def _finite(x: float, fallback: float) -> float:
    return float(x) if math.isfinite(x) and x > 0 else float(fallback)


def _no_correspondences() -> Correspondences:
    empty = np.zeros(0, dtype=np.int64)
    return Correspondences(empty, empty.copy(), np.zeros(0), np.zeros(0))


def _triangles(cons: np.ndarray, pts: np.ndarray, min_area2: float) -> np.ndarray:
    """Triangles ``u < v < w`` of a consistency graph, first by ``u``, at most MAX_TRIANGLES.

    Degenerate ones (twice the area squared below ``min_area2``, e.g. three
    features on one line of a shaft) give no stable rotation and are skipped.
    """
    out: list[np.ndarray] = []
    total = 0
    n = cons.shape[0]
    upper = np.triu(cons, 1)
    for u in range(n):
        nb = np.flatnonzero(upper[u])
        if nb.size < 2:
            continue
        sub = np.triu(cons[np.ix_(nb, nb)], 1)
        vi, wi = np.nonzero(sub)
        if vi.size == 0:
            continue
        tri = np.column_stack([np.full(vi.size, u), nb[vi], nb[wi]])
        e1 = pts[tri[:, 1]] - pts[tri[:, 0]]
        e2 = pts[tri[:, 2]] - pts[tri[:, 0]]
        c = np.cross(e1, e2)
        area2 = np.einsum("ij,ij->i", c, c)
        tri = tri[area2 > min_area2**2]
        out.append(tri)
        total += tri.shape[0]
        if total >= MAX_TRIANGLES:
            break
    if not out:
        return np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(out)[:MAX_TRIANGLES]
