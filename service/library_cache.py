"""The similarity library of one API process: descriptor matrices, rebuilt when the
Redis version moves, and the feature sets read so far.

The descriptors live in Redis (``jobs/library.py``); each API process keeps them
as a matrix and checks one version counter per request, so ``similar`` over
1,000 clouds is a matrix-vector product.  One :class:`LibraryCache` per process,
held by the service state (``AppState.library``).

Each row knows its cloud's tenant; a request ranks only its caller's tenant's
rows (``Snapshot.view``, reached through ``service.views.library_view``), so no
name or label of another tenant's cloud reaches it.

Partial queries (``similar?mode=partial``) vote in a :class:`hks.part_index.PartIndex`
of the view's clouds (:meth:`LibraryCache.part_index`): each cloud's index entry
(its local shape descriptors at its feature set's sample points, over its
analysed points) is read from the store, where the worker's analysis put it
(``Artifact.PART_INDEX``), or made here (0.02-0.27 s) for a cloud analysed before
that or by another version of the core, and then stored in the cloud's results
(``ArtifactStore.add_to_results``): made once, read by every later process and
replica.  It is kept while the cloud is in the
library, with the model's views (:func:`hks.visibility.model_views`), which the
worker stores in the entry.  An entry stored before entries carried them is
upgraded lazily: it joins the index as it is (the vote needs the descriptors
only), a query makes the views of the few models it checks
(:meth:`hks.part_index.IndexEntry.views`, in place, so every later query of
this process finds them), and :meth:`LibraryCache.store_views` stores those
entries again with them; an index is built per snapshot and tenant from those
entries, reusing the previous index's KD-trees of the radii that no added or
deleted cloud touches.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from redis import Redis

from hks.descriptors import DESCRIPTOR_VERSION, DescriptorParams, GlobalDescriptor
from hks.feature_sets import FeatureSet
from hks.part_index import IndexEntry, PartIndex, model_entry, query_entry, query_entry_of
from jobs import library
from jobs.artifacts import Artifact, decode_feature_set, decode_part_index, decode_unavailable
from jobs.errors import ArtifactMissing, CloudGone
from jobs.records import DEFAULT_TENANT
from jobs.store import ArtifactStore

log = logging.getLogger(__name__)


class FeaturesUnavailable(Exception):
    """The cloud has no (readable) feature set: too large, or analysed by another version."""

    def __init__(self, cloud_id: str) -> None:
        super().__init__(cloud_id)
        self.cloud_id = cloud_id


class _Replaced(Exception):
    """The cloud's results set holds another part-index entry than the one read."""


@dataclass
class Snapshot:
    """The library at one version: descriptor matrices and what ranks need to name rows."""

    version: int
    ids: list[str]
    index: dict[str, int]
    names: list[str | None]
    labels: dict[str, list[str]]
    descriptors: list[GlobalDescriptor]
    matrices: dict[bool, np.ndarray]  # scale_invariant -> (n, d)
    derived: dict[tuple[Any, ...], Any] = field(default_factory=dict)  # norms, views
    tenants: list[str] = field(default_factory=list)

    def view(self, tenant: str | None) -> Snapshot:
        """The rows of ``tenant`` (all of them for None: an admin, or no request).
        Cached on the snapshot, per tenant."""
        if tenant is None:
            return self
        key = ("view", tenant)
        got = self.derived.get(key)
        if got is None:
            rows = [i for i, t in enumerate(self.tenants) if t == tenant]
            ids = [self.ids[i] for i in rows]
            got = Snapshot(
                version=self.version,
                ids=ids,
                index={c: k for k, c in enumerate(ids)},
                names=[self.names[i] for i in rows],
                labels={c: self.labels[c] for c in ids if c in self.labels},
                descriptors=[self.descriptors[i] for i in rows],
                matrices={
                    si: m[rows] if rows else np.zeros((0, 0)) for si, m in self.matrices.items()
                },
                tenants=[tenant] * len(rows),
            )
            self.derived[key] = got
        return got

    def distances(self, scale_invariant: bool, i: int) -> np.ndarray:
        """Descriptor distance from row ``i`` to every row: one matrix-vector product."""
        L = self.matrices[scale_invariant]
        key = ("sqnorms", scale_invariant)
        sq = self.derived.get(key)
        if sq is None:
            sq = self.derived[key] = np.einsum("ij,ij->i", L, L)
        d2 = sq - 2.0 * (L @ L[i]) + sq[i]
        d2[i] = 0.0
        return np.sqrt(np.maximum(d2, 0.0))

    def nearest(self, scale_invariant: bool, i: int, limit: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``limit`` rows nearest row ``i`` (itself excluded), nearest first, ties by row.

        Same order as ``hks.descriptors.rank_descriptors``, with a partial sort: ~0.1 ms
        for 1,000 clouds against ~1 ms for the full sort."""
        d = self.distances(scale_invariant, i)
        d[i] = np.inf
        k = min(limit, d.shape[0] - 1)
        if k <= 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        part = np.argpartition(d, k - 1)[:k] if k < d.shape[0] else np.arange(d.shape[0])
        # rows tied with the k-th distance outside the partition lose to lower indices
        # only in exact ties, which the lexsort below settles among the kept ones
        part = part[np.lexsort((part, d[part]))]
        return part.astype(np.int64), d[part]


@dataclass(frozen=True)
class _Entry:
    raw: bytes
    name: str | None
    descriptor: GlobalDescriptor
    vector: np.ndarray
    vector_si: np.ndarray
    tenant: str


class LibraryCache:
    """Per API process: the library as matrices, rebuilt when the Redis version moves.

    A rebuild (after any add, delete or label change) reads the whole hash (~3 kB
    of JSON a cloud) but parses only the entries that changed; any other request
    costs one ``GET`` of the version.  Feature sets for partial
    matching are read from the store on first use and kept while their cloud is in
    the library.
    """

    def __init__(self) -> None:
        self._snap: Snapshot | None = None
        self._lock = threading.Lock()
        self._features: dict[str, FeatureSet] = {}
        # cloud id -> (raw entry, name, descriptor, vector, scale-invariant vector):
        # a rebuild parses only new or changed entries
        self._parsed: dict[str, _Entry] = {}
        # partial matching's index: an entry per cloud, the last index per tenant
        self._index_entries: dict[str, IndexEntry] = {}
        self._indexes: dict[str | None, PartIndex] = {}
        self._index_lock = threading.Lock()
        # index entries read from the store / made here (stored by another version,
        # or before the worker stored them) / of those, stored for the next process:
        # what an operator (and the tests) can see
        self.entries_read = 0
        self.entries_made = 0
        self.entries_stored = 0
        # entries read without their model's views (stored before entries carried
        # them), by cloud, until a query has made the views and store_views has
        # stored them: the first query on an old library must not make the views
        # of every model it indexes (~35 ms each: 286 s for 1,000 clouds under load)
        self._without_views: dict[str, IndexEntry] = {}
        self._views_lock = threading.Lock()
        # of those, stored again with the views a query made
        self.views_stored = 0
        # partial queries' scan entries cut from the scan's own entry / computed
        self.queries_read = 0
        self.queries_made = 0

    def snapshot(self, redis: Redis) -> Snapshot:
        v = library.version(redis)
        snap = self._snap
        if snap is not None and snap.version == v:
            return snap
        with self._lock:
            if self._snap is not None and self._snap.version == v:
                return self._snap
            snap = self._build(library.load(redis))
            self._snap = snap
            self._features = {k: f for k, f in self._features.items() if k in snap.index}
            self._index_entries = {k: e for k, e in self._index_entries.items() if k in snap.index}
            with self._views_lock:
                self._without_views = {
                    k: e for k, e in self._without_views.items() if k in snap.index
                }
            return snap

    def _build(self, data: library.LibraryData) -> Snapshot:
        want = DescriptorParams()
        parsed: dict[str, _Entry] = {}
        for cid, raw in data.entries.items():
            old = self._parsed.get(cid)
            if old is not None and old.raw == raw:
                parsed[cid] = old
                continue
            try:
                entry = library.parse_entry(raw)
                d = GlobalDescriptor.from_dict(entry["descriptor"])
            except (KeyError, TypeError, ValueError):
                continue
            if d.params != want or d.version != DESCRIPTOR_VERSION:
                continue  # made by another version of the server: not comparable
            parsed[cid] = _Entry(
                raw,
                entry.get("name"),
                d,
                d.vector(),
                d.vector(scale_invariant=True),
                entry.get("tenant") or DEFAULT_TENANT,
            )
        self._parsed = parsed
        ids = sorted(parsed)
        rows = [parsed[c] for c in ids]
        mats = {
            si: np.vstack([r.vector_si if si else r.vector for r in rows])
            if rows
            else np.zeros((0, 0))
            for si in (False, True)
        }
        return Snapshot(
            version=data.version,
            ids=ids,
            index={c: i for i, c in enumerate(ids)},
            names=[r.name for r in rows],
            labels=data.labels,
            descriptors=[r.descriptor for r in rows],
            matrices=mats,
            tenants=[r.tenant for r in rows],
        )

    def part_index(
        self, store: ArtifactStore, view: Snapshot, exclude: str | None = None
    ) -> PartIndex:
        """The partial-matching index of a (tenant's) view: its clouds with a readable
        feature set, but ``exclude``.  Built once per view and exclusion (cached on
        the view); a cloud's entry is made on its first index and kept.

        ``exclude``: the scan of the query.  Uploaded, it joined the library (a new
        view), but its own entry is not needed to rank it: without it the index
        has the clouds of the view before the upload, whose stacked descriptors
        the previous index has (reused), and the scan's entry (~1 s for three
        radii under load) is made only when another query needs it."""
        key = ("part_index", exclude if exclude in view.index else None)
        got = view.derived.get(key)
        if got is not None:
            return got
        with self._index_lock:
            got = view.derived.get(key)
            if got is not None:
                return got
            entries: dict[str, IndexEntry] = {}
            for cid in view.ids:
                if cid == exclude:
                    continue
                e = self._index_entries.get(cid)
                if e is None:
                    try:
                        e = self._index_entry(store, cid)
                    except FeaturesUnavailable:  # too large, or another version's
                        continue
                    self._index_entries[cid] = e
                entries[cid] = e
            tenant = view.tenants[0] if view.tenants and len(set(view.tenants)) == 1 else None
            index = PartIndex(entries, previous=self._indexes.get(tenant))
            self._indexes[tenant] = index
            view.derived[key] = index
            return index

    def query_entry(self, store: ArtifactStore, cloud_id: str, fs: FeatureSet) -> IndexEntry:
        """A partial query's entry for the scan ``cloud_id`` (feature set ``fs``): cut
        from the scan's own part-index entry (:func:`hks.part_index.query_entry_of`:
        the same numbers) when this cache or the store has it, else computed from
        its analysed points (:func:`hks.part_index.query_entry`, 0.1-1 s of FPFH:
        a cloud analysed before the worker stored entries)."""
        own = self._index_entries.get(cloud_id)
        if own is None:
            try:
                own = decode_part_index(store.open_array(cloud_id, Artifact.PART_INDEX))
            except ArtifactMissing:
                own = None
            if own is not None:
                with self._index_lock:  # an index of a later view reads it from here
                    own = self._index_entries.setdefault(cloud_id, own)
                self._note_without_views(cloud_id, own)
        q = query_entry_of(own) if own is not None else None
        if q is not None:
            self.queries_read += 1
            return q
        self.queries_made += 1
        return query_entry(fs, cloud_points(store, cloud_id))

    def _index_entry(self, store: ArtifactStore, cloud_id: str) -> IndexEntry:
        """The entry the worker stored (~0.5 ms to read); made here (0.02-0.27 s) for a
        cloud analysed before the worker stored entries, or by another version of
        the core: the same entry either way (both are ``model_entry`` of the stored
        feature set and points), and stored in the cloud's results so that no
        process makes it again (:meth:`_make_entry`).  A stored entry without its
        model's views is returned as it is: the views of the few a query checks
        are made then, and stored by :meth:`store_views`.

        Raises
        ------
        FeaturesUnavailable
            No feature set, or the worker stored why it has no entry."""
        try:
            stored = decode_part_index(store.open_array(cloud_id, Artifact.PART_INDEX))
        except ArtifactMissing:
            if Artifact.PART_INDEX in _unavailable(store, cloud_id):
                # the worker could not make it (no feature set, or Open3D refused the
                # cloud) and said why: making it again here would fail the same way
                raise FeaturesUnavailable(cloud_id) from None
            stored = None
        if stored is not None:
            self.entries_read += 1
            self._note_without_views(cloud_id, stored)
            return stored
        e = self._make_entry(store, cloud_id)
        self.entries_made += 1
        return e

    @property
    def entries_without_views(self) -> int:
        """Entries read without their model's views whose views no query has made
        (or whose storing is still to come): what is left of an old library's
        upgrade."""
        with self._views_lock:
            return len(self._without_views)

    def _note_without_views(self, cloud_id: str, entry: IndexEntry) -> None:
        """Remember an entry read from the store without its model's views, for
        :meth:`store_views` once a query has made them."""
        if not entry.has_views:
            with self._views_lock:
                self._without_views.setdefault(cloud_id, entry)

    def store_views(self, store: ArtifactStore) -> int:
        """Store again, with their views, the entries read without them whose views
        a query has made since (:meth:`hks.part_index.IndexEntry.views`: the coarse
        check and the ranking of the models a partial query checks, ~35 ms CPU a
        model): after each partial query, so an old library is upgraded a few
        entries a query, each entry once, and no later process makes them again.
        Returns how many were stored.

        Each entry is taken out of the pending ones under a lock, so two threads of
        this process never store the same one; two processes (replicas) that both
        made an entry's views write the same bytes (the views are a function of
        the sample), renamed over the same file.  See :meth:`_store_views`."""
        with self._views_lock:
            ready = [(c, e) for c, e in self._without_views.items() if e.has_views]
            for c, _ in ready:
                del self._without_views[c]
        return sum(self._store_views(store, c, e) for c, e in ready)

    def _store_views(self, store: ArtifactStore, cloud_id: str, entry: IndexEntry) -> bool:
        """A stored entry written before entries carried their model's views, whose
        views a query has made: stored again with them, write-through as
        :meth:`_make_entry`.  Not stored (logged) when the pinned results set holds
        another entry (a re-analysis meanwhile, whose worker stored its own
        views), nor when the cloud is gone or the volume refuses the file."""

        def make() -> np.ndarray:
            pinned = decode_part_index(store.open_array(cloud_id, Artifact.PART_INDEX))
            if pinned is None or not np.array_equal(pinned.sample, entry.sample):
                raise _Replaced(cloud_id)
            return entry.as_record()

        try:
            if store.add_to_results(cloud_id, Artifact.PART_INDEX, make):
                self.views_stored += 1
                return True
        except (OSError, CloudGone, ArtifactMissing, _Replaced) as err:
            log.warning("views of the part-index entry of %s not stored: %r", cloud_id, err)
        return False

    def _make_entry(self, store: ArtifactStore, cloud_id: str) -> IndexEntry:
        """Make the cloud's entry and store it write-through: the store pins the
        cloud's results set, the entry is made from it and added to it.  Failing to
        store it (a full or read-only volume, the cloud deleted or re-analysed
        meanwhile) is logged and ignored: the entry made is used all the same."""
        made: list[IndexEntry] = []

        def make() -> np.ndarray:
            # the feature set read from the pinned set, not this cache's copy (which
            # may be an earlier analysis'): the stored entry is that set's own
            made.append(model_entry(load_features(store, cloud_id), cloud_points(store, cloud_id)))
            return made[0].as_record()

        try:
            if store.add_to_results(cloud_id, Artifact.PART_INDEX, make):
                self.entries_stored += 1
        except (OSError, CloudGone, ArtifactMissing) as err:
            log.warning("part-index entry of %s not stored: %r", cloud_id, err)
        if not made:  # the store had no results set to pin: made, not stored
            made.append(model_entry(self.features(store, cloud_id), cloud_points(store, cloud_id)))
        return made[0]

    def features(self, store: ArtifactStore, cloud_id: str) -> FeatureSet:
        fs = self._features.get(cloud_id)
        if fs is None:
            fs = load_features(store, cloud_id)
            self._features[cloud_id] = fs
        return fs


def cloud_points(store: ArtifactStore, cloud_id: str) -> np.ndarray | None:
    """The analysed points of a cloud (its feature set's sample indexes them), or
    None when they are gone."""
    try:
        return np.asarray(store.open_array(cloud_id, Artifact.POINTS), dtype=np.float64)
    except ArtifactMissing:
        return None


def _unavailable(store: ArtifactStore, cloud_id: str) -> dict[str, str]:
    """The derived results the worker could not compute, and why (what
    ``service.views.unavailable_reason`` reads one of; that module imports this one)."""
    try:
        return decode_unavailable(store.open_array(cloud_id, Artifact.UNAVAILABLE))
    except ArtifactMissing:
        return {}


def load_features(store: ArtifactStore, cloud_id: str) -> FeatureSet:
    """The stored feature set of a cloud (the contract's codec).

    Raises
    ------
    FeaturesUnavailable
        None stored, or one another version of the core wrote.
    """
    try:
        blob = store.open_array(cloud_id, Artifact.FEATURES)
    except ArtifactMissing:
        raise FeaturesUnavailable(cloud_id) from None
    fs = decode_feature_set(blob)
    if fs is None:
        raise FeaturesUnavailable(cloud_id)
    return fs
