"""The visible-surface side of partial matching (hks.visibility) and the two-sided
ranking of hks.partial: an open box against a closed one, a part against a larger
variant of it, complete and merged scans not penalised, the same answer twice."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hks import analyze_points
from hks.farthest_points import farthest_point_sample
from hks.feature_sets import FeatureSet, features_of
from hks.part_index import PartIndex, model_entry, query_entry
from hks.partial import identify, match_distance, rank_partial_poses
from hks.visibility import (
    VISIBILITY_POINTS,
    _hidden_point_removal,
    _visible_from,
    model_views,
    two_sided_distance,
    view_candidates,
    visible_surface,
)
from synthetic import csg
from synthetic import scanner as sc
from synthetic.csg import Box, Difference, Union


def _box(half, at=(0.0, 0.0, 0.0)) -> Box:
    return Box(t=np.asarray(at, dtype=np.float64), half=np.asarray(half, dtype=np.float64))


def _bracket(base_length: float) -> Union:
    """An L-bracket whose base runs ``base_length`` from its wall: a longer one holds
    every view of a shorter one exactly (the shorter is a piece of it)."""
    t, w, h = 0.25, 1.0, 1.4
    base = _box((base_length / 2, w / 2, t / 2), at=(base_length / 2 - 1.0, 0, 0))
    wall = _box((t / 2, w / 2, h / 2), at=(-1.0 + t / 2, 0, h / 2 - t / 2 + 0.01))
    return Union([base, wall])


SHAPES = {
    "bracket": _bracket(2.0),
    "longer bracket": _bracket(2.6),
    "closed box": _box((1.0, 0.7, 0.5)),
    # the same outside, a pocket 0.5 deep open at the top: walls 0.15 thick
    "open box": Difference(_box((1.0, 0.7, 0.5)), _box((0.85, 0.55, 0.5), at=(0, 0, 0.3))),
}


@pytest.fixture(scope="module")
def surfaces() -> dict[str, np.ndarray]:
    return {k: csg.sample_part(v, 30_000, seed=1, pose=False) for k, v in SHAPES.items()}


@pytest.fixture(scope="module")
def library(surfaces) -> dict[str, FeatureSet]:
    rng = np.random.default_rng(2)
    return {
        k: features_of(analyze_points(p[rng.permutation(p.shape[0])[:3000]]))
        for k, p in surfaces.items()
    }


def _view(surface: np.ndarray, direction, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = np.asarray(direction, dtype=np.float64)
    q = sc.single_view(surface, d / np.linalg.norm(d), rng)
    return q[rng.permutation(q.shape[0])[:2000]]


def _scan(surfaces, name: str, direction, seed: int = 5) -> FeatureSet:
    return features_of(analyze_points(_view(surfaces[name], direction, seed)))


def test_view_candidates_cover_the_sphere_evenly():
    d = view_candidates()
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    # every direction of the sphere within ~40 degrees of a candidate
    probe = np.random.default_rng(0).normal(size=(2000, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    assert float((probe @ d.T).max(axis=1).min()) > math.cos(math.radians(40))


def test_what_a_model_shows_is_kept_and_the_same(surfaces):
    model = surfaces["open box"][farthest_point_sample(surfaces["open box"], 512)]
    dirs = view_candidates()
    first = _visible_from(model, dirs)
    assert _visible_from(model.copy(), dirs) is first  # the same bytes: kept
    assert np.array_equal(first, _hidden_point_removal(model, dirs))
    assert not first.flags.writeable
    assert first.sum(axis=1).min() > 0 and first.sum(axis=1).max() < model.shape[0]


def _fields(v) -> tuple:
    return (v.directions.tobytes(), v.visible, v.coverage, v.unseen, v.rms)


@pytest.mark.parametrize("name", ["bracket", "open box"])
def test_given_views_and_the_unseen_only_check_change_nothing(surfaces, name):
    s = surfaces[name]
    model = s[farthest_point_sample(s, 1024)]
    views = model_views(model)
    assert views.shape == (view_candidates().shape[0], VISIBILITY_POINTS)
    assert np.array_equal(
        views, _hidden_point_removal(model[:VISIBILITY_POINTS], view_candidates())
    )
    # a single view and two merged ones (the second direction's scoring too)
    scans = [
        _view(s, [0.6, -0.5, 0.6], 1),
        np.vstack([_view(s, [0, 0, 1], 1), _view(s, [0, 0, -1], 2)]),
    ]
    for scan in scans:
        full = visible_surface(scan, model, gate=0.12, unit=0.05)
        assert math.isfinite(full.rms)
        assert _fields(visible_surface(scan, model, gate=0.12, unit=0.05, views=views)) == _fields(
            full
        )
        only = visible_surface(scan, model, gate=0.12, unit=0.05, rms=False)
        assert _fields(only)[:4] == _fields(full)[:4] and math.isnan(only.rms)
    with pytest.raises(ValueError, match="views of shape"):
        visible_surface(scans[0], model, gate=0.12, views=views[:, :100])


def test_a_complete_scan_leaves_no_visible_surface_unexplained(surfaces):
    model = surfaces["closed box"][farthest_point_sample(surfaces["closed box"], 1024)]
    rng = np.random.default_rng(3)
    scan = surfaces["closed box"][rng.permutation(30_000)[:3000]]
    v = visible_surface(scan, model, gate=0.12)
    assert v.unseen == 0.0 and v.visible > 0


def test_a_single_view_is_seen_from_its_own_direction(surfaces):
    s = surfaces["bracket"]
    model = s[farthest_point_sample(s, 1024)]
    d = np.array([0.6, -0.5, 0.6]) / np.linalg.norm([0.6, -0.5, 0.6])
    v = visible_surface(_view(s, d, 1), model, gate=0.12)
    assert v.directions.shape == (1, 3)
    assert float(v.directions[0] @ d) > 0.8  # measured 0.9-0.99
    assert v.coverage > 0.9 and v.unseen < 0.05


def test_two_merged_views_are_seen_from_two_directions(surfaces):
    s = surfaces["closed box"]
    model = s[farthest_point_sample(s, 1024)]
    a, b = np.array([0.3, 0.2, 1.0]), np.array([-0.3, -0.2, -1.0])
    merged = np.vstack([_view(s, a, 1), _view(s, b, 2)])
    v = visible_surface(merged, model, gate=0.12)
    assert v.directions.shape == (2, 3)
    assert v.coverage > 0.9 and v.unseen < 0.05


@pytest.mark.parametrize("seed", [5, 6])
def test_the_scan_of_a_shorter_bracket_leaves_the_longer_ones_end_unseen(surfaces, library, seed):
    """The longer bracket holds the view exactly: the support residuals are alike
    (measured 0.159 / 0.163 and 0.163 / 0.155), and support alone ranked the longer
    one first for seed 6; the base it shows beyond the scan ranks it second."""
    f = _scan(surfaces, "bracket", (-0.2, -0.5, 0.8), seed)
    lib = [library["bracket"], library["longer bracket"]]
    order, dist, regs = rank_partial_poses(f, lib)
    assert order.tolist() == [0, 1] and dist[0] < dist[1]
    right = match_distance(f, lib[0], regs[0])[1]
    longer = match_distance(f, lib[1], regs[1])[1]
    assert right is not None and longer is not None
    assert longer.unseen > right.unseen + 0.05  # measured 0.125-0.128 against 0.004-0.007
    assert two_sided_distance(regs[1].support_residual, longer) == dist[1]


@pytest.mark.parametrize(
    ("name", "direction"),
    [
        ("open box", (0.3, 0.2, 1.0)),  # into the pocket
        ("open box", (0.5, -0.6, 0.6)),  # the pocket and two outer walls
        ("closed box", (0.3, 0.2, 1.0)),  # its lid where the open box has none
    ],
)
def test_an_open_box_and_a_closed_box_are_told_apart(surfaces, library, name, direction):
    f = _scan(surfaces, name, direction)
    keys = ["closed box", "open box", "bracket"]
    order, dist, _ = rank_partial_poses(f, [library[k] for k in keys])
    assert keys[order[0]] == name
    assert np.all(np.diff(dist) >= 0)


def test_the_same_query_twice_gives_the_same_answer(surfaces, library):
    f = _scan(surfaces, "open box", (0.5, -0.6, 0.6))
    keys = sorted(library)
    index = PartIndex({k: model_entry(library[k]) for k in keys})
    runs = [identify(f, index, library.__getitem__, verified=3) for _ in range(2)]
    assert [h.key for h in runs[0]] == [h.key for h in runs[1]]
    assert [h.distance for h in runs[0]] == [h.distance for h in runs[1]]
    a, b = runs[0][0].visibility, runs[1][0].visibility
    assert a is not None and b is not None
    assert np.array_equal(a.directions, b.directions) and a.rms == b.rms


def test_registering_in_threads_gives_the_same_answer_bit_for_bit(surfaces, library, monkeypatch):
    """identify registers its verified clouds in VERIFY_THREADS threads: each cloud's
    numbers are its own, so one thread or several give the same hits and poses."""
    import hks.partial as partial

    f = _scan(surfaces, "bracket", (0.6, -0.5, 0.6))
    keys = sorted(library)
    index = PartIndex({k: model_entry(library[k]) for k in keys})
    runs = []
    for threads in (1, 3):
        monkeypatch.setattr(partial, "VERIFY_THREADS", threads)
        runs.append(identify(f, index, library.__getitem__, verified=3))
    assert [h.key for h in runs[0]] == [h.key for h in runs[1]]
    assert [h.distance for h in runs[0]] == [h.distance for h in runs[1]]
    for a, b in zip(runs[0], runs[1], strict=True):
        ra, rb = a.registration, b.registration
        assert (ra is None) == (rb is None)
        if ra is not None and rb is not None:
            assert np.array_equal(ra.rotation, rb.rotation)
            assert np.array_equal(ra.translation, rb.translation)
            assert ra.support_residual == rb.support_residual


def test_views_read_with_the_entries_give_the_answer_of_views_made_now(surfaces, library):
    """identify's coarse check and ranking read each model's views from its index
    entry (stored with it by the worker): the same hits, poses and visibilities as
    entries whose views are made during the query, with no view kept anywhere."""
    from hks import visibility
    from hks.part_index import IndexEntry

    f = _scan(surfaces, "bracket", (0.6, -0.5, 0.6))
    keys = sorted(library)
    stored = {k: IndexEntry.from_record(model_entry(library[k]).as_record()) for k in keys}
    assert all(e.has_views for e in stored.values())
    runs = []
    for entries in (stored, {k: model_entry(library[k]) for k in keys}):
        visibility._visibility_cache.clear()
        runs.append(identify(f, PartIndex(entries), library.__getitem__, verified=3))
        if entries is stored:  # no hidden point removal ran: every view was read
            assert not visibility._visibility_cache
    assert [h.key for h in runs[0]] == [h.key for h in runs[1]]
    assert [(h.distance, h.coarse_score) for h in runs[0]] == [
        (h.distance, h.coarse_score) for h in runs[1]
    ]
    for a, b in zip(runs[0], runs[1], strict=True):
        assert (a.registration is None) == (b.registration is None)
        if a.registration is not None and b.registration is not None:
            assert np.array_equal(a.registration.rotation, b.registration.rotation)
            assert np.array_equal(a.registration.translation, b.registration.translation)
        assert (a.visibility is None) == (b.visibility is None)
        if a.visibility is not None and b.visibility is not None:
            assert np.array_equal(a.visibility.directions, b.visibility.directions)
            assert (a.visibility.unseen, a.visibility.rms) == (
                b.visibility.unseen,
                b.visibility.rms,
            )


def test_identify_reads_the_views_of_the_checked_models_only(surfaces, library):
    """The vote reads the descriptors alone; the views (what an old library's entries
    lack, ~35 ms each to make) are made only for the models the coarse check poses,
    so the API upgrades an old library a few entries a query
    (``service.library_cache.LibraryCache.store_views``)."""
    from hks.part_index import IndexEntry, query_entry
    from hks.partial import VOTED

    f = _scan(surfaces, "bracket", (0.6, -0.5, 0.6))
    made = {k: model_entry(library[k]) for k in sorted(library)}
    for checked in (1, 2):
        # each run with entries of its own, without views (as read from an old record)
        entries = {k: IndexEntry.from_record(e.as_record()) for k, e in made.items()}
        for e in entries.values():
            e._views.clear()
        index = PartIndex(entries)
        short = [k for k, _ in index.shortlist(query_entry(f), VOTED)]
        assert len(short) > checked, short  # some shortlisted models are not checked
        identify(f, index, library.__getitem__, verified=1, checked=checked)
        assert {k for k, e in entries.items() if e.has_views} == set(short[:checked])


def test_a_part_voted_below_a_dozen_variants_of_it_is_registered_and_wins(monkeypatch):
    """At 1,000 clouds a dozen variants of a scanned part's family (every dimension
    redrawn by up to 30 %) outvote the part itself: the vote is local shape only
    (bench/scans.py: a gear single view's own part voted 13th, a slotted plate's
    table scan 18th).  identify checks every voted cloud coarsely
    (hks.partial.CHECKED) and registers the best 6 by that check
    (hks.partial.VERIFIED), so the part, 13th by votes, is registered and ranked
    first.  The vote is given (twelve variant entries, three variants four times
    each, one vote more than the part): the candidate counts are under test.
    With the counts before issue 14's (the first 12 checked, 4 registered) the part
    was never registered and a variant came first (measured: the bracket 0.57,
    the best variant 1.18; before, a variant first at 1.34)."""
    import hks.partial as partial

    fam = "l_bracket"
    rng = np.random.default_rng(3)
    points = {fam: csg.sample_part(csg.part(fam, 0), 2000, seed=1, pose=False)}
    for k in (1, 2, 3):
        points[f"v{k}"] = csg.sample_part(csg.part(fam, k, jitter=0.3), 1500, seed=k, pose=False)
    fsets = {k: features_of(analyze_points(p)) for k, p in points.items()}
    surface = csg.sample_part(csg.part(fam, 0), 30_000, seed=2, pose=False)
    view = sc.single_view(surface, sc.random_direction(rng), rng)
    view = view[rng.permutation(view.shape[0])[:2000]]
    scan = features_of(analyze_points(view))
    library = {fam: fsets[fam]} | {f"v{k}{c}": fsets[f"v{k}"] for k in (1, 2, 3) for c in "abcd"}
    index = PartIndex(
        {k: model_entry(f, points[k[:2] if k != fam else fam]) for k, f in library.items()}
    )
    votes = np.array([13.0 if k == fam else 14.0 for k in index.keys])
    monkeypatch.setattr(index, "votes", lambda query, exclude=(): votes)
    assert partial.CHECKED >= 13 and partial.VERIFIED >= 1

    hits = identify(scan, index, library.__getitem__, points=view)
    assert [k for k, _ in index.shortlist(query_entry(scan, view), 24)].index(fam) == 12
    assert hits[0].key == fam and hits[0].registration is not None
    registered = [h for h in hits if h.registration is not None]
    assert len(registered) == min(partial.VERIFIED, len(hits))
    assert all(h.distance > hits[0].distance for h in registered[1:])
    # the counts before: the part unchecked, never registered, a variant first
    before = identify(scan, index, library.__getitem__, points=view, checked=12, verified=4)
    assert before[0].key != fam
    assert next(h for h in before if h.key == fam).registration is None
