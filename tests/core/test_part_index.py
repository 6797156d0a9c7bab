"""The fast global stage of partial matching (hks.part_index): descriptors, votes,
coarse poses, determinism.  Pure core: feature sets made of a farthest-point
sample only (what the index reads)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hks.farthest_points import farthest_point_sample
from hks.feature_sets import SAMPLE_POINTS, FeatureSet
from hks.part_index import (
    CONTAINMENT_SLACK,
    DESCRIPTOR_SIZE,
    INDEX_KEYPOINTS,
    VOTE_SHARPNESS,
    IndexEntry,
    PartIndex,
    coarse_poses,
    diameter,
    local_shapes,
    model_entry,
    query_entry,
    query_entry_of,
    width,
)
from synthetic import csg
from synthetic.scanner import random_direction, random_pose, single_view
from synthetic.scans import plane_cut

FAMILIES = ("l_bracket", "flange", "stepped_shaft", "hex_nut", "slotted_plate", "gear")


def _sampled(points: np.ndarray) -> FeatureSet:
    """A feature set with no features, only its sample (all the index reads)."""
    idx = farthest_point_sample(points, min(SAMPLE_POINTS, points.shape[0]))
    hull = np.ptp(points, axis=0)
    area = 2.0 * float(hull[0] * hull[1] + hull[1] * hull[2] + hull[0] * hull[2])
    z = np.zeros(0)
    return FeatureSet(
        points=np.zeros(0, dtype=np.int64),
        xyz=np.zeros((0, 3)),
        persistence=z,
        scale_range=np.zeros((0, 2)),
        rows=np.zeros((0, 1)),
        eigenvalues=np.ones(1),
        area=area,
        small_t_exponents=np.zeros(0, dtype=np.int64),
        small_t=np.zeros((0, 0)),
        near_boundary=np.zeros(0, dtype=bool),
        sample=points[idx],
        sample_index=idx,
        sample_spacing=math.sqrt(area / idx.shape[0]),
        spacing=math.sqrt(area / points.shape[0]),
    )


def _model(points: np.ndarray) -> IndexEntry:
    return model_entry(_sampled(points), points)


def _query(points: np.ndarray) -> IndexEntry:
    return query_entry(_sampled(points), points)


@pytest.fixture(scope="module")
def models() -> dict[str, np.ndarray]:
    return {f: csg.sample_part(csg.part(f, 0), 6000, seed=1, pose=False) for f in FAMILIES}


def _moved(points: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    T = random_pose(np.random.default_rng(seed), 5.0)
    return points @ T[:3, :3].T + T[:3, 3], T


def test_local_shapes_barely_change_under_a_rigid_motion(models):
    s = _sampled(models["flange"]).sample
    moved, _ = _moved(s, 3)
    kp = np.arange(INDEX_KEYPOINTS)
    a = local_shapes(s, kp, 0.3)
    b = local_shapes(moved, kp, 0.3)
    assert a.shape == (INDEX_KEYPOINTS, 33)
    # square roots of normalised histograms: unit rows where a keypoint has neighbours
    assert np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    # the voxel grid is the frame's, so a moved cloud is resampled a little
    # differently: a keypoint's descriptor moves, but much less than the distance
    # between two keypoints' descriptors
    same = np.linalg.norm(a - b, axis=1)
    other = np.linalg.norm(a - np.roll(b, 1, axis=0), axis=1)
    print(f"median distance: same keypoint {np.median(same):.3f}, another {np.median(other):.3f}")
    assert np.median(same) < 0.5 * np.median(other)


def test_a_plane_cut_piece_votes_for_its_part_and_is_posed_on_it(models):
    index = PartIndex({f: _model(p) for f, p in models.items()})
    for k, fam in enumerate(FAMILIES):
        scan = csg.sample_part(csg.part(fam, 0), 4000, seed=20 + k, pose=False)
        piece, _ = _moved(plane_cut(scan, 0.3, seed=k), 40 + k)
        q = _query(piece)
        short = index.shortlist(q, 3)
        assert fam in [key for key, _ in short], (fam, short)
        poses = coarse_poses(q, index.entry(fam))
        assert len(poses) == 8 and poses[0].overlap >= poses[-1].overlap  # the default n
        cp = poses[0]
        assert cp.overlap > 0.6, (fam, cp.overlap)
        # the coarse pose puts the piece on its part (up to the part's symmetries: an
        # L-bracket lies on itself turned over): its points near the model's surface
        moved = q.sample @ cp.rotation.T + cp.translation
        d = cKDTree(models[fam]).query(moved)[0]
        assert np.median(d) < 2.0 * q.sample_spacing, (fam, np.median(d))


def test_a_model_smaller_than_the_scan_gets_no_vote(models):
    big = models["flange"]
    small = 0.5 * big  # the same shape at half the size: cannot hold the scan
    index = PartIndex({"big": _model(big), "small": _model(small)})
    q = _query(plane_cut(big, 0.2, seed=1))
    v = dict(zip(index.keys, index.votes(q), strict=True))
    assert v["small"] == 0.0 and v["big"] > 0.0


def test_votes_are_deterministic_and_independent_of_insertion_order(models):
    entries = {f: _model(p) for f, p in models.items()}
    q = _query(plane_cut(models["gear"], 0.3, seed=5))
    a = PartIndex(entries)
    b = PartIndex(dict(reversed(list(entries.items()))))
    assert a.keys == b.keys
    np.testing.assert_array_equal(a.votes(q), b.votes(q))
    again = _model(models["gear"])
    for k, d in entries["gear"].descriptors.items():
        np.testing.assert_array_equal(d, again.descriptors[k])
    pa, pb = coarse_poses(q, a.entry("gear"))[0], coarse_poses(q, b.entry("gear"))[0]
    assert pa.overlap == pb.overlap
    np.testing.assert_array_equal(pa.rotation, pb.rotation)
    np.testing.assert_array_equal(pa.translation, pb.translation)


def _fresh(e: IndexEntry) -> IndexEntry:
    """The same entry without anything computed on it (views, KD-tree, draws)."""
    return IndexEntry(e.keypoints, e.descriptors, e.diameter, e.sample, e.sample_spacing)


def _same_poses(a, b) -> bool:
    return len(a) == len(b) and all(
        p.overlap == q.overlap
        and np.array_equal(p.rotation, q.rotation)
        and np.array_equal(p.translation, q.translation)
        for p, q in zip(a, b, strict=True)
    )


def test_coarse_poses_are_the_same_with_the_entries_caches_warm_or_cold(models):
    # a query posed on several models reuses its draws (and a model posed twice):
    # the poses are those of fresh entries
    entries = {f: _model(p) for f, p in models.items()}
    for k, own in enumerate(("gear", "flange")):
        q = _query(plane_cut(models[own], 0.3, seed=k))
        posed = 0
        for f in ("gear", "flange", "hex_nut", own):
            warm = coarse_poses(q, entries[f])  # empty where f lacks the scan's radius
            posed += bool(warm)
            assert _same_poses(warm, coarse_poses(_fresh(q), _fresh(entries[f]))), f
        assert coarse_poses(q, entries[own]) and posed >= 3, (own, posed)


def test_an_entry_keeps_its_views_through_its_record_and_reads_old_records(models):
    from numpy.lib import recfunctions

    from hks.visibility import model_views

    entry = _model(models["flange"])
    assert not entry.has_views
    rec = entry.as_record()  # makes them
    assert entry.has_views
    back = IndexEntry.from_record(rec)
    assert back.has_views and np.array_equal(back.views(), model_views(entry.sample))
    assert back.views().dtype == bool and not back.views().flags.writeable
    assert back.as_record().tobytes() == rec.tobytes()
    # a record written before entries carried views: read, the views made on use
    old = recfunctions.drop_fields(rec, ["view_params", "view_points", "views"], usemask=False)
    legacy = IndexEntry.from_record(old)
    assert not legacy.has_views
    assert np.array_equal(legacy.views(), back.views()) and legacy.has_views
    # views made with other visibility constants are not read
    other = rec.copy()
    other["view_params"][0, 0] += 1
    assert not IndexEntry.from_record(other).has_views


def test_an_index_built_on_a_previous_one_votes_as_a_fresh_one(models):
    entries = {f: _model(p) for f, p in models.items()}
    q = _query(plane_cut(models["hex_nut"], 0.3, seed=2))
    first = PartIndex(entries)
    first.votes(q)  # stacks the descriptors of the scan's radius
    # one cloud deleted, one added: stacks reused where the radius' clouds are the same
    changed = {k: e for k, e in entries.items() if k != "l_bracket"}
    changed["other"] = _model(2.0 * models["stepped_shaft"])
    incremental = PartIndex(changed, previous=first)
    fresh = PartIndex(changed)
    np.testing.assert_array_equal(incremental.votes(q), fresh.votes(q))
    assert "l_bracket" not in incremental.keys
    # nothing changed: every stack is reused and the votes are the same
    same = PartIndex(entries, previous=first)
    np.testing.assert_array_equal(same.votes(q), first.votes(q))


def test_the_scan_itself_in_the_library_changes_no_other_vote(models):
    """A service's scan is in its library too: excluded, it must not take part (it
    is every keypoint's exact match, and a vote is relative to the best match)."""
    piece = plane_cut(models["flange"], 0.3, seed=4)
    entries = {f: _model(p) for f, p in models.items()}
    q = _query(piece)
    alone = PartIndex(entries).votes(q)
    with_scan = PartIndex({**entries, "scan": _model(piece)})
    v = with_scan.votes(q, exclude=["scan"])
    assert v[with_scan.keys.index("scan")] == 0.0
    np.testing.assert_allclose(np.delete(v, with_scan.keys.index("scan")), alone, rtol=1e-6)


@pytest.mark.parametrize("family", ["flange", "gear"])
def test_a_scans_query_entry_cut_from_its_model_entry_is_the_computed_one(models, family):
    """The service cuts a partial query's descriptors from the scan's stored model
    entry instead of computing them again: the same arrays, bit for bit, at the
    query's radius (which the model entry's radii always include)."""
    piece = plane_cut(models[family], 0.3, seed=4)
    computed = _query(piece)
    cut = query_entry_of(_model(piece))
    assert cut is not None
    assert list(cut.descriptors) == list(computed.descriptors)
    step = next(iter(computed.descriptors))
    assert cut.descriptors[step].dtype == computed.descriptors[step].dtype
    assert np.array_equal(cut.descriptors[step], computed.descriptors[step])
    assert np.array_equal(cut.keypoints, computed.keypoints)
    assert np.array_equal(cut.sample, computed.sample)
    assert (cut.diameter, cut.sample_spacing) == (computed.diameter, computed.sample_spacing)
    # an entry without the query's radius (made with other radii) gives none
    own = _model(piece)
    bare = IndexEntry(own.keypoints, {}, own.diameter, own.sample, own.sample_spacing)
    assert query_entry_of(bare) is None


def _near(q: np.ndarray, distance: float, rng: np.random.Generator) -> np.ndarray:
    """A unit descriptor at ``distance`` (Euclidean) from the unit descriptor ``q``."""
    n = rng.standard_normal(q.shape[0])
    n -= (n @ q) * q
    n /= np.linalg.norm(n)
    theta = 2.0 * math.asin(distance / 2.0)
    return math.cos(theta) * q + math.sin(theta) * n


def _entry(desc: np.ndarray, cloud: np.ndarray) -> IndexEntry:
    """An index entry of ``desc`` on the first points of ``cloud`` as keypoints."""
    return IndexEntry(
        keypoints=cloud[: desc.shape[0]],
        descriptors={0: desc.astype(np.float32)},
        diameter=diameter(cloud),
        sample=cloud,
        sample_spacing=0.1,
    )


def test_the_cloud_nearest_for_most_keypoints_outranks_one_nearly_as_near_to_all():
    """A same-family variant is nearly as near to every keypoint of a scan as its
    part is (bench/scans.py's 1,000-cloud library: the right part 10th-60th for a
    third of the scans with a kernel as wide as the median best distance).  The part
    is nearest for 24 of 40 keypoints, the variant for the other 16 and a little
    farther (half the best distance more) for the 24: the part must win."""
    rng = np.random.default_rng(7)
    Q = rng.standard_normal((40, DESCRIPTOR_SIZE))
    Q /= np.linalg.norm(Q, axis=1, keepdims=True)
    best = 0.05  # every keypoint's best distance
    part = np.stack([_near(q, best if i < 24 else 3 * best, rng) for i, q in enumerate(Q)])
    variant = np.stack([_near(q, 1.5 * best if i < 24 else best, rng) for i, q in enumerate(Q)])
    cloud = rng.standard_normal((200, 3))

    index = PartIndex({"part": _entry(part, cloud), "variant": _entry(variant, cloud)})
    v = dict(zip(index.keys, index.votes(_entry(Q, cloud)), strict=True))
    assert v["part"] > v["variant"] > 0, v
    assert [k for k, _ in index.shortlist(_entry(Q, cloud), 2)] == ["part", "variant"]


def test_one_descriptor_nearest_to_many_keypoints_does_not_outvote_the_part():
    """A hub: at 1,000 clouds one descriptor of a thin gear variant was the nearest
    of 84 of a flange view's 256 keypoints (flat faces' keypoints are all alike),
    nearer than the flange's own (0.22 against 0.48), and the gear was voted first
    for gear, flange and slotted-plate views alike (bench/vote_recall.py).  Here
    40 of 64 keypoints are alike, and the hub's one descriptor is nearer to each of
    them than the part's own; the part is nearest for the other 24.  A descriptor
    matches only the keypoint it is nearest to, so the hub gets about one
    keypoint's vote (40 before: it outvoted the part)."""
    rng = np.random.default_rng(3)

    def unit(x: np.ndarray) -> np.ndarray:
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    centre = unit(rng.standard_normal(DESCRIPTOR_SIZE))
    alike = np.stack([_near(centre, 0.1, rng) for _ in range(40)])
    distinct = unit(rng.standard_normal((24, DESCRIPTOR_SIZE)))
    Q = np.vstack([alike, distinct])
    part = np.stack([_near(q, 0.2 if i < 40 else 0.05, rng) for i, q in enumerate(Q)])
    hub = np.vstack([centre[None], unit(rng.standard_normal((63, DESCRIPTOR_SIZE)))])
    cloud = rng.standard_normal((200, 3))

    index = PartIndex({"part": _entry(part, cloud), "hub": _entry(hub, cloud)})
    v = dict(zip(index.keys, index.votes(_entry(Q, cloud)), strict=True))
    assert v["part"] > 20.0 and v["hub"] < 2.0, v
    assert [k for k, _ in index.shortlist(_entry(Q, cloud), 2)] == ["part", "hub"]


def test_width_is_a_plates_thickness_in_any_pose(models):
    plate = models["slotted_plate"]
    axes = np.linalg.eigh(np.cov(plate.T))[1]
    thickness = float(np.ptp(plate @ axes[:, 0]))  # its thinnest principal axis
    for seed in range(4):
        moved, _ = _moved(plate, seed)
        # a plate 10 times longer than thick: 0.2 rad off its normal adds twice the
        # thickness, and a coarse grid of directions is that far apart
        assert width(moved) == pytest.approx(thickness, rel=0.02), seed


def test_a_model_thinner_than_the_scan_gets_no_vote(models):
    """As long as the part, but half as thick: it cannot hold a piece of the part."""
    flange = models["flange"]
    axes = np.linalg.eigh(np.cov(flange.T))[1]
    c = flange.mean(axis=0)
    thin_axis = axes[:, 0]
    thin = flange - 0.5 * np.outer((flange - c) @ thin_axis, thin_axis)
    index = PartIndex({"flange": _model(flange), "thin": _model(thin)})
    q = _query(_moved(plane_cut(flange, 0.2, seed=1), 2)[0])
    # the diameter alone would let it vote
    assert index.entry("thin").diameter * CONTAINMENT_SLACK >= q.diameter
    v = dict(zip(index.keys, index.votes(q), strict=True))
    assert v["thin"] == 0.0 and v["flange"] > 0.0, v


def test_a_few_flying_points_do_not_make_a_scan_wider_than_its_part(models):
    """The farthest-point sample keeps the outliers cleaning left: five points off
    a plate's face make its untrimmed width several times its thickness."""
    plate = models["slotted_plate"]
    normal = np.linalg.eigh(np.cov(plate.T))[1][:, 0]
    piece = plane_cut(plate, 0.2, seed=3)
    flying = piece[:5] + 3.0 * width(plate) * normal
    q = _query(np.vstack([piece, flying]))
    assert q.width() > 2.0 * width(plate)
    index = PartIndex({"plate": _model(plate)})
    assert index.votes(q)[0] > 0.0


def test_the_coarse_check_prefers_the_part_to_a_hub_at_equal_votes():
    """A single view of an L-bracket against six families, each complete (4,000
    points) and as two sparse variants (1,000 points, every dimension redrawn by up
    to 30 %): the complete flange collected more votes when a cloud's descriptor
    could match any number of keypoints (its faces and edges are as near to the
    bracket's), and the mutual vote puts the bracket first.  The check must prefer
    the bracket by itself, with the votes equal: the view does not lie on the
    flange under any coarse pose, and the bracket explains all of its own visible
    surface.  identify registers the best by the check (verified=0 here: the
    order alone, no registration), so the bracket is the one registered with
    verified=1."""
    from hks.partial import coarse_check, identify

    lib = {}
    for f in FAMILIES:
        lib[f] = csg.sample_part(csg.part(f, 0), 4000, seed=1, pose=False)
        for k in (1, 2):
            lib[f"{f}-v{k}"] = csg.sample_part(csg.part(f, k, jitter=0.3), 1000, seed=k, pose=False)
    index = PartIndex({k: _model(p) for k, p in lib.items()})
    surface = csg.sample_part(csg.part("l_bracket", 0), 30_000, seed=2, pose=False)
    rng = np.random.default_rng(0)
    view = single_view(surface, random_direction(rng), rng)
    view = view[rng.permutation(view.shape[0])[:2000]]
    scan = _sampled(view)
    q = query_entry(scan, view)
    short = index.shortlist(q, 6)
    assert short[0][0] == "l_bracket" and "flange" in [k for k, _ in short]
    checks = {k: coarse_check(q, index.entry(k), 1.0) for k, _ in short}
    assert checks["l_bracket"].score > checks["flange"].score
    assert checks["flange"].overlap < checks["l_bracket"].overlap
    hits = identify(scan, index, lambda k: pytest.fail(f"registered {k}"), points=view, verified=0)
    assert hits[0].key == "l_bracket"
    assert [h.coarse_score for h in hits] == sorted((h.coarse_score for h in hits), reverse=True)
    again = identify(scan, index, lambda k: pytest.fail(f"registered {k}"), points=view, verified=0)
    assert [(h.key, h.coarse_score) for h in hits] == [(h.key, h.coarse_score) for h in again]


def _mutual_votes(index: PartIndex, query: IndexEntry, allowed: list[str]) -> np.ndarray:
    """The vote as :meth:`PartIndex.votes` defines it, computed cloud by cloud: a
    descriptor matches only the keypoint it is nearest to; a keypoint votes
    ``exp(-((d - d_1) / h)^2)`` for each allowed cloud with a match of it."""
    step, Q = next(iter(query.descriptors.items()))
    S = {k: index.entry(k).descriptors[step] @ Q.T for k in allowed}
    nearest = np.max(np.vstack([s for s in S.values() if s.shape[0]]), axis=0)
    qn = np.einsum("ij,ij->i", Q, Q)
    d1 = np.sqrt(np.maximum(qn + 1.0 - 2.0 * nearest, 0.0))
    h = max(VOTE_SHARPNESS * float(np.median(d1)), 1e-6)
    v = np.zeros(len(index.keys))
    for k, s in S.items():
        best = np.full(Q.shape[0], -np.inf, dtype=np.float32)
        if s.shape[0]:
            kp = s.argmax(axis=1)
            np.maximum.at(best, kp, s[np.arange(s.shape[0]), kp])
        dist = np.sqrt(np.maximum(qn + 1.0 - 2.0 * best, 0.0))
        v[index.keys.index(k)] = np.exp(-(((dist - d1) / h) ** 2)).sum()
    return v


def test_the_vote_does_not_depend_on_how_its_product_is_cut(monkeypatch):
    """The vote multiplies the allowed clouds' rows in products of at most
    VOTE_CHUNK_ROWS rows (runs of consecutive allowed clouds, cut inside a cloud
    when longer): the votes are the same bits whatever the cut, and those of the
    definition computed cloud by cloud.  Clouds of 0-40 descriptors, some left out
    (``exclude``) so that the allowed ones form several runs."""
    from hks import part_index

    rng = np.random.default_rng(11)

    def unit(x: np.ndarray) -> np.ndarray:
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    cloud = rng.standard_normal((200, 3))
    sizes = [17, 40, 0, 3, 25, 1, 33, 12, 40, 8]
    entries = {
        f"c{i}": _entry(unit(rng.random((n, DESCRIPTOR_SIZE))), cloud) for i, n in enumerate(sizes)
    }
    entries["c2"] = _entry(np.zeros((0, DESCRIPTOR_SIZE)), cloud)
    index = PartIndex(entries)
    Q = unit(rng.random((30, DESCRIPTOR_SIZE))).astype(np.float32)
    query = _entry(Q, cloud)
    exclude = ("c1", "c5", "c6")
    votes = {}
    for rows in (1, 5, 16, 39, 4096):
        monkeypatch.setattr(part_index, "VOTE_CHUNK_ROWS", rows)
        votes[rows] = index.votes(query, exclude)
    for rows, v in votes.items():
        assert np.array_equal(v, votes[4096]), rows
    allowed = [k for k in index.keys if k not in exclude and k != "c2"]
    assert np.allclose(votes[4096], _mutual_votes(index, query, allowed), rtol=1e-6, atol=1e-9)
    assert all(votes[4096][index.keys.index(k)] == 0.0 for k in (*exclude, "c2"))
    assert all(votes[4096][index.keys.index(k)] > 0.0 for k in allowed)
