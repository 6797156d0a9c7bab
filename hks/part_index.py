"""The fast global stage of partial matching: which few library parts can a scan be
a piece of, among thousands, in milliseconds.

:func:`hks.registration.register` decides whether a scan lies on a model, but
costs 0.1-0.5 s a pair; a library of 1,000 clouds cannot be registered in full
for every query.  This module shortlists (Rusu's FPFH; Lowe's voting over a
shared index):

1. **Local shape descriptors** (:func:`local_shapes`): FPFH at each of
   INDEX_KEYPOINTS farthest-point keypoints of a cloud's stored sample, over the
   neighbours within a radius ``r``.  Normalised histograms do not see the
   density, and ``r`` is absolute (millimetres): a piece of a part has the
   descriptors of that part at the same radius, and a part of another size
   other ones.  Radii lie on a
   grid of half octaves; each library cloud is described at the radii from
   ``diagonal / 21`` to ``diagonal / 8`` (:data:`RADIUS_SPAN`), a scan at the
   one nearest ``diagonal / 10``, so that a scan whose diagonal is 0.6-1 times
   its part's meets its part at a radius both have.
2. **Voting** (:meth:`PartIndex.shortlist`): every scan keypoint finds its
   nearest descriptor in each library cloud described at its radius (one matrix
   product over all of them: a KD-tree in 33 dimensions was 10-50x slower), among
   the cloud's descriptors that have it as *their* nearest keypoint (mutual: one
   descriptor near many of a scan's alike keypoints is a hub, not evidence), and
   votes for the clouds where it is nearest, little for those only nearly as
   near (:data:`VOTE_SHARPNESS`: a same-family variant is nearly as near to every
   keypoint); clouds that cannot hold the scan get none: a piece is never longer
   (:func:`diameter`) nor wider (:func:`width`, the thickness of a plate) than
   its part.
3. **Coarse poses** (:func:`coarse_poses`): for the best-voted clouds, RANSAC over
   triplets of descriptor matches (rigid, Kabsch) scored by the fraction of scan
   keypoints that land on the model's sample; :func:`hks.partial.coarse_check`
   re-ranks the voted clouds under the best of them, and the best few go on to the
   full registration with these poses among its starts.

Everything is deterministic: KD-tree ties break by index, RANSAC draws from a
fixed seed, and ranks break ties by cloud key.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from .errors import HKSError
from .feature_sets import FeatureSet
from .visibility import VIEW_PARAMS, model_views

#: keypoints described per library cloud: the first of its stored farthest-point
#: sample
INDEX_KEYPOINTS = 256
#: keypoints of a scan that vote (the vote's cost is proportional to them; 128 lost
#: the `bin` of bench/scans.py from the 4 best-voted on one of its 2 single views)
QUERY_KEYPOINTS = 256
#: radii are ``2 ** (k / 2)`` (analysed units, mm): half-octave steps
RADIUS_STEPS_PER_OCTAVE = 2
#: a library cloud is described at the radii between diagonal / 21 and diagonal / 8
RADIUS_SPAN = (1.0 / 21.0, 1.0 / 8.0)
#: a scan at the grid radius nearest diagonal / 10
QUERY_RADIUS = 1.0 / 10.0
#: FPFH: three angle histograms of 11 bins
DESCRIPTOR_SIZE = 33
#: FPFH is computed on a voxel grid this many times finer than its radius
VOXELS_PER_RADIUS = 5.0
#: a model can hold a scan whose diameter is at most this much larger than its own
#: (noise, flying points the cleaning left)
CONTAINMENT_SLACK = 1.08
#: the scan's width (:func:`width`) is trimmed to these quantiles of its extent along
#: each direction: the farthest-point sample keeps the flying points cleaning left,
#: and one of them off a plate's face would make the scan as wide as the plate is long
WIDTH_TRIM = 0.02
#: directions :func:`width` measures extents along (a Fibonacci sphere)
WIDTH_DIRECTIONS = 256
#: a keypoint's vote for a cloud falls off as ``exp(-((d - d_1) / h)^2)`` with
#: ``h`` this fraction of the median best distance ``d_1``.  Measured on 21 single /
#: two-view scans of 7 parts against the 1,000-cloud library of bench/scans.py
#: (same-family variants as distractors): 1.0 put the right part in the 4
#: best-voted for 12 and in the 24 for 15; 0.5: 13 / 18; 0.25: 14 / 19; 0.125: 14 /
#: 19; 0.0625: 14 / 18 (near the nearest-only vote).  A broad kernel lets every
#: variant whose descriptors are nearly as close collect nearly a full vote.
#: With the mutual matches of :meth:`PartIndex.votes` (bench/vote_recall.py, 42
#: single views, 1,000 clouds: the right part among the 4 best-voted for 27, 19
#: without) 0.125 put it there for 28, 0.5 for 26, 1.0 for 16.
VOTE_SHARPNESS = 0.25
#: rows of the stacked descriptors a product of the vote takes at most (4 MB of
#: similarities against 256 scan keypoints, which the argmax and max that follow read
#: while they are in cache).  Measured on 12 scans of bench/query_profile.py at 1,000
#: clouds, one BLAS thread, least of 3 runs: 1,024-32,768 rows within 10 % of each
#: other; 0.02-0.07 s a vote against 0.10-0.40 s for 65,536-row slices taking the
#: clouds between allowed ones with them (the same votes, bit for bit)
VOTE_CHUNK_ROWS = 4096
#: triplets drawn; a triplet's edges are checked by lookups in a table of the pairs
#: of matches that agree, so drawing is cheap: a pair of matches agrees for only
#: 8-28 % of pairs, and 3,000 draws left 1-12 agreeing triplets on 24 of the 28
#: queries of bench/scans.py (30,000: 19-960)
RANSAC_TRIALS = 30000
#: agreeing triplets posed (the first drawn), which bounds the Kabsch and scoring
#: work on a part whose faces agree everywhere (a plate: 28 % of the pairs)
RANSAC_HYPOTHESES = 256
RANSAC_SEED = 20240611
#: version of :meth:`IndexEntry.as_record`'s layout; a record also carries the
#: constants its descriptors were made with (:func:`_entry_params`), so a change of
#: either makes stored entries unreadable (the reader makes them again)
INDEX_ENTRY_VERSION = 1


def radius_of(step: int) -> float:
    return float(2.0 ** (step / RADIUS_STEPS_PER_OCTAVE))


def _step_of(radius: float) -> float:
    return RADIUS_STEPS_PER_OCTAVE * math.log2(radius)


def diameter(points: np.ndarray) -> float:
    """The largest distance between two of the points (a piece of a part never has a
    larger one than the part: unlike a bounding box, this does not depend on the
    pose)."""
    if points.shape[0] < 2:
        return 0.0
    P = np.asarray(points, dtype=np.float64)
    far = P[np.argmax(np.linalg.norm(P - P.mean(axis=0), axis=1))]
    # both ends a, b of the diameter D lie at least D - max_c from the centroid
    # (|a - m| >= |a - b| - |b - m|), and D is at least the farthest distance from
    # any point: only the points at least that far from the centroid can be ends
    c = np.linalg.norm(P - P.mean(axis=0), axis=1)
    cand = P[c >= float(np.max(np.linalg.norm(P - far, axis=1))) - float(c.max()) - 1e-12]
    best = 0.0
    for i in range(0, cand.shape[0], 512):
        d = np.linalg.norm(cand[i : i + 512, None] - cand[None], axis=2)
        best = max(best, float(d.max()))
    return best


def _directions(n: int) -> np.ndarray:
    """``n`` unit vectors spread over the sphere (Fibonacci), one a row."""
    g = np.arange(n) + 0.5
    z = 1.0 - 2.0 * g / n
    phi = math.pi * (1.0 + math.sqrt(5.0)) * g
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


_WIDTH_DIRECTIONS = _directions(WIDTH_DIRECTIONS)


def width(points: np.ndarray, trim: float = 0.0) -> float:
    """The smallest extent of the points along a direction (a plate's thickness, a
    shaft's diameter): like :func:`diameter`, a piece of a part is never wider than
    the part, whatever the pose, and unlike it a thin part is told from a thick one
    as long.  The best of WIDTH_DIRECTIONS directions, refined on finer grids
    around it (on 256 directions alone a plate 10 times longer than thick measured
    up to 1.5 times its thickness, by the pose).  ``trim``: the extent between the
    points of rank ``trim`` and ``1 - trim`` along each direction (robust to a few
    outliers)."""
    if points.shape[0] < 2:
        return 0.0
    P = np.asarray(points, dtype=np.float64)
    k = int(trim * (P.shape[0] - 1))

    def extents(D: np.ndarray) -> np.ndarray:
        X = D @ P.T  # a direction a row: partitioned along contiguous rows
        if k > 0:  # order statistics (np.quantile was 10x slower)
            X = np.partition(X, [k, X.shape[1] - 1 - k], axis=1)
            return np.asarray(X[:, X.shape[1] - 1 - k] - X[:, k])
        return np.asarray(X.max(axis=1) - X.min(axis=1))

    e = extents(_WIDTH_DIRECTIONS)
    d = _WIDTH_DIRECTIONS[int(np.argmin(e))]
    best = float(e.min())
    grid = np.linspace(-1.0, 1.0, 9)
    a, b = (g.ravel() for g in np.meshgrid(grid, grid))
    for r in (0.2, 0.05, 0.0125):  # radians: the coarse grid is ~0.22 apart
        u = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(d, u)
        D = d + r * (a[:, None] * u + b[:, None] * v)
        D /= np.linalg.norm(D, axis=1, keepdims=True)
        e = extents(D)
        if float(e.min()) < best:
            best, d = float(e.min()), D[int(np.argmin(e))]
    return best


def local_shapes(points: np.ndarray, keypoints: np.ndarray, radius: float) -> np.ndarray:
    """FPFH descriptors (Rusu, Blodow & Beetz 2009, Open3D's) of a cloud at some of
    its points.

    Normals: PCA over the neighbours within two voxels, turned towards the cloud's centroid (inward
    on a complete part, and on a single view too, whose centroid lies behind its
    surface): a scan and its model then orient them alike, as FPFH needs.
    Measured against a sign-blind histogram of normal angles, elevations and
    distances (the first version of this index): the piece's own part was voted
    first for 18 of 18 plane-cut pieces of 6 generated families, against 13.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
        The cloud: the whole analysed cloud where there is one (a 1,024-point
        sample is 2-3 spacings per radius on a part of 5,000 points: too few
        neighbours for a stable histogram, and the other wall of a thin part
        within reach).
    keypoints : ndarray of shape (p,), int
        Rows of ``points`` to describe.
    radius : float
        Support radius (same units as ``points``).

    Returns
    -------
    ndarray of shape (p, 33), float32
        Square roots of the histograms normalised to sum 1 (the Euclidean distance
        between two is their Hellinger distance); zeros where a keypoint has no
        neighbour within ``radius``.
    """
    import open3d as o3d  # here: the import costs ~0.5 s and only partial matching needs it

    P = np.array(points, dtype=np.float64)  # a copy: Open3D cannot read a read-only map
    kp = np.asarray(keypoints, dtype=np.int64)
    if kp.shape[0] == 0 or P.shape[0] < 4:
        return np.zeros((kp.shape[0], DESCRIPTOR_SIZE), dtype=np.float32)
    # on a voxel grid of radius / VOXELS_PER_RADIUS (as Open3D's own registration
    # pipeline): a scan and a model of any density are described on the same
    # density, and the cost is bounded (~80 neighbours a radius on a face)
    voxel = float(radius) / VOXELS_PER_RADIUS
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P)).voxel_down_sample(voxel)
    V = np.asarray(pc.points)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel, max_nn=30))
    pc.orient_normals_towards_camera_location(P.mean(axis=0))
    F = np.asarray(
        o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
            pc, o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=100)
        ).data
    ).T
    # each keypoint takes the descriptor of its voxel point
    F = F[cKDTree(V).query(P[kp])[1]]
    total = F.sum(axis=1, keepdims=True)
    F = np.divide(F, total, out=np.zeros_like(F), where=total > 0)
    return np.sqrt(F).astype(np.float32)


@dataclass(frozen=True)
class IndexEntry:
    """What the index knows of one cloud: keypoints and their descriptors per radius.

    Attributes
    ----------
    keypoints : ndarray of shape (p, 3)
        Analysed-cloud frame.
    descriptors : dict step -> ndarray of shape (p, d)
        At radius :func:`radius_of` ``(step)``.
    diameter : float
        :func:`diameter` of the sample.
    sample : ndarray of shape (s, 3)
        The stored sample (coarse poses are scored on it).
    sample_spacing : float
    """

    keypoints: np.ndarray
    descriptors: dict[int, np.ndarray]
    diameter: float
    sample: np.ndarray
    sample_spacing: float
    _tree: list[cKDTree] = field(default_factory=list, repr=False, compare=False)
    _width: list[float] = field(default_factory=list, repr=False, compare=False)
    # step -> the query side of :func:`coarse_poses` (a scan's, the same for every
    # model it is posed on)
    _draws: dict[int, _Draws] = field(default_factory=dict, repr=False, compare=False)
    _views: list[np.ndarray] = field(default_factory=list, repr=False, compare=False)

    def tree(self) -> cKDTree:
        """KD-tree of the sample (built once)."""
        if not self._tree:
            self._tree.append(cKDTree(self.sample))
        return self._tree[0]

    def views(self) -> np.ndarray:
        """:func:`hks.visibility.model_views` of the sample (computed once, or read
        with the stored record): what the coarse check and the ranking of a
        registered model (:mod:`hks.visibility`) need of the model."""
        if not self._views:
            self._views.append(model_views(self.sample))
        return self._views[0]

    @property
    def has_views(self) -> bool:
        """Whether :meth:`views` is at hand (computed, or read with the record)."""
        return bool(self._views)

    def width(self, trim: float = 0.0) -> float:
        """:func:`width` of the sample (the untrimmed one computed once: a model's;
        a scan's is trimmed, WIDTH_TRIM)."""
        if trim > 0:
            return width(self.sample, trim)
        if not self._width:
            self._width.append(width(self.sample))
        return self._width[0]

    def as_record(self) -> np.ndarray:
        """The entry as one structured row (shape (1,)), arrays only: what the worker
        stores (a plain ``.npy``, the same bytes for the same entry).

        The fields' shapes follow the entry (keypoints, radii, sample size), so
        the dtype is the entry's own; :meth:`from_record` reads any of them.  The
        model's :meth:`views` go with it (computed here when not at hand: ~35 ms),
        bit-packed, with the visibility constants they were made with (left out
        when Open3D cannot make them: the query makes them, as it did before
        entries carried them)."""
        steps = sorted(self.descriptors)
        p = self.keypoints.shape[0]
        d = self.descriptors[steps[0]].shape[1] if steps else DESCRIPTOR_SIZE
        try:
            views: np.ndarray | None = np.packbits(self.views(), axis=1)
        except RuntimeError:  # Open3D's hull refused the sample: the entry without them
            views = None
        rec = np.zeros(
            1,
            dtype=[
                ("version", "<i8"),
                ("params", "<f8", (len(_entry_params()),)),
                ("diameter", "<f8"),
                ("sample_spacing", "<f8"),
                ("steps", "<i8", (len(steps),)),
                ("keypoints", "<f8", (p, 3)),
                ("descriptors", "<f4", (len(steps), p, d)),
                ("sample", "<f8", (self.sample.shape[0], 3)),
            ]
            + (
                []
                if views is None
                else [
                    ("view_params", "<f8", (len(VIEW_PARAMS),)),
                    ("view_points", "<i8"),
                    ("views", "u1", views.shape),
                ]
            ),
        )
        rec["version"] = INDEX_ENTRY_VERSION
        rec["params"] = _entry_params()
        rec["diameter"] = self.diameter
        rec["sample_spacing"] = self.sample_spacing
        rec["steps"] = steps
        rec["keypoints"] = self.keypoints
        if steps:
            rec["descriptors"] = np.stack([self.descriptors[k] for k in steps])
        rec["sample"] = self.sample
        if views is not None:
            rec["view_params"] = VIEW_PARAMS
            rec["view_points"] = self.views().shape[1]
            rec["views"] = views
        return rec

    @classmethod
    def from_record(cls, rec: np.ndarray) -> IndexEntry:
        """Inverse of :meth:`as_record` (the same arrays, bit for bit).

        Raises
        ------
        HKSError
            A record of another layout version or made with other index constants.
        """
        names = rec.dtype.names or ()
        version = int(rec["version"][0]) if "version" in names and rec.shape == (1,) else -1
        if version != INDEX_ENTRY_VERSION:
            raise HKSError(
                f"index entry version {version}, this library reads {INDEX_ENTRY_VERSION}",
                version=version,
            )
        if not np.array_equal(np.asarray(rec["params"][0]), _entry_params()):
            raise HKSError("index entry made with other index constants", version=version)
        r = rec[0]
        steps = [int(k) for k in r["steps"]]
        desc = np.array(r["descriptors"], dtype=np.float32)
        entry = cls(
            keypoints=np.array(r["keypoints"], dtype=np.float64),
            descriptors={k: desc[i] for i, k in enumerate(steps)},
            diameter=float(r["diameter"]),
            sample=np.array(r["sample"], dtype=np.float64),
            sample_spacing=float(r["sample_spacing"]),
        )
        # the views: absent from a record written before they were stored, and
        # ignored when made with other visibility constants (made again on use)
        if "views" in names and np.array_equal(np.asarray(r["view_params"]), VIEW_PARAMS):
            n = int(r["view_points"])
            views = np.unpackbits(np.asarray(r["views"]), axis=1, count=n).astype(bool)
            views.flags.writeable = False
            entry._views.append(views)
        return entry


def _entry_params() -> np.ndarray:
    """The constants a model entry's descriptors depend on."""
    return np.array(
        [
            INDEX_KEYPOINTS,
            RADIUS_STEPS_PER_OCTAVE,
            *RADIUS_SPAN,
            DESCRIPTOR_SIZE,
            VOXELS_PER_RADIUS,
        ],
        dtype=np.float64,
    )


def _spacing(fs: FeatureSet) -> float:
    sp = fs.sample_spacing
    return float(sp) if math.isfinite(sp) and sp > 0 else 1.0


def _keypoints(
    fs: FeatureSet, points: np.ndarray | None, count: int = INDEX_KEYPOINTS
) -> tuple[np.ndarray, np.ndarray]:
    """The cloud the descriptors are computed over and the keypoints' rows in it."""
    kp = min(int(count), fs.sample.shape[0])
    if points is None or fs.sample_index.shape[0] < kp:
        return fs.sample, np.arange(kp)
    return np.asarray(points, dtype=np.float64), fs.sample_index[:kp]


def model_entry(fs: FeatureSet, points: np.ndarray | None = None) -> IndexEntry:
    """A library cloud's entry: described at every grid radius of RADIUS_SPAN.

    ``points``: the analysed cloud the feature set was made from (its sample's
    indices point into it); descriptors over the sample alone without it."""
    diam = diameter(fs.sample)
    steps: list[int] = []
    if diam > 0:
        lo = math.ceil(_step_of(diam * RADIUS_SPAN[0]))
        hi = math.floor(_step_of(diam * RADIUS_SPAN[1]))
        steps = list(range(lo, hi + 1))
    P, kp = _keypoints(fs, points)
    return IndexEntry(
        keypoints=P[kp],
        descriptors={k: local_shapes(P, kp, radius_of(k)) for k in steps},
        diameter=diam,
        sample=fs.sample,
        sample_spacing=_spacing(fs),
    )


def query_entry(fs: FeatureSet, points: np.ndarray | None = None) -> IndexEntry:
    """A scan's entry: described at the one grid radius nearest QUERY_RADIUS x its
    diameter (``points`` as in :func:`model_entry`)."""
    diam = diameter(fs.sample)
    desc = {}
    P, kp = _keypoints(fs, points, QUERY_KEYPOINTS)
    if diam > 0:
        k = round(_step_of(diam * QUERY_RADIUS))
        desc[k] = local_shapes(P, kp, radius_of(k))
    return IndexEntry(
        keypoints=P[kp],
        descriptors=desc,
        diameter=diam,
        sample=fs.sample,
        sample_spacing=_spacing(fs),
    )


def query_entry_of(entry: IndexEntry) -> IndexEntry | None:
    """The scan's query entry (:func:`query_entry`) cut from its own model entry
    (:func:`model_entry` of the same feature set and points), or None when that
    entry lacks the query's radius or keypoints.

    A model entry is described at every grid radius from diameter / 21 to
    diameter / 8, and the query radius (the grid radius nearest diameter / 10)
    always lies among them; its keypoints are a farthest-point prefix of the same
    sample, and a keypoint's FPFH does not depend on which others are described:
    the rows are those :func:`query_entry` computes, bit for bit, without
    computing them again (the worker stores every cloud's model entry)."""
    if entry.diameter <= 0:
        return None
    step = round(_step_of(entry.diameter * QUERY_RADIUS))
    desc = entry.descriptors.get(step)
    kp = min(QUERY_KEYPOINTS, entry.sample.shape[0])
    if desc is None or QUERY_KEYPOINTS > INDEX_KEYPOINTS or entry.keypoints.shape[0] < kp:
        return None
    return IndexEntry(
        keypoints=entry.keypoints[:kp],
        descriptors={step: desc[:kp]},
        diameter=entry.diameter,
        sample=entry.sample,
        sample_spacing=entry.sample_spacing,
    )


class PartIndex:
    """The descriptors of many clouds, one matrix per radius, for voting.

    Immutable once built: the library cache builds a new one (from the entries it
    keeps per cloud) when clouds are added or deleted; ``keys`` are sorted, so
    the same entries give the same index whatever the order they came in.
    """

    def __init__(
        self, entries: Mapping[str, IndexEntry], *, previous: PartIndex | None = None
    ) -> None:
        """``previous``: an index of an earlier library; its stacked descriptors of a
        radius are reused where the clouds described at that radius are the same
        (adding one cloud restacks its 2-3 radii only)."""
        self.keys = sorted(entries)
        self.entries = [entries[k] for k in self.keys]
        self._row = {k: i for i, k in enumerate(self.keys)}
        self.diameters = np.array([e.diameter for e in self.entries], dtype=np.float64)
        self.widths = np.array([e.width() for e in self.entries], dtype=np.float64)
        self._stacks: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._by_step: dict[int, list[int]] = {}
        for i, e in enumerate(self.entries):
            for k in e.descriptors:
                self._by_step.setdefault(k, []).append(i)
        if previous is not None:
            for k, rows in self._by_step.items():
                old = previous._by_step.get(k)
                got = previous._stacks.get(k)
                if (
                    got is not None
                    and old is not None
                    and len(old) == len(rows)
                    and all(
                        previous.entries[a] is self.entries[b]
                        for a, b in zip(old, rows, strict=True)
                    )
                ):
                    self._stacks[k] = got

    def __len__(self) -> int:
        return len(self.keys)

    def entry(self, key: str) -> IndexEntry:
        return self.entries[self._row[key]]

    def _stack(self, step: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Every cloud's descriptors at a radius, one matrix, and where each cloud's
        rows start."""
        got = self._stacks.get(step)
        if got is None:
            rows = self._by_step.get(step, [])
            if not rows:
                return None
            blocks = [self.entries[i].descriptors[step] for i in rows]
            starts = np.cumsum([0] + [b.shape[0] for b in blocks[:-1]])
            got = self._stacks[step] = (np.vstack(blocks), starts)
        return got

    def votes(self, query: IndexEntry, exclude: Iterable[str] = ()) -> np.ndarray:
        """Votes of the scan's keypoints for every cloud (in ``keys`` order).

        Each keypoint finds, in every cloud described at the scan's radius, its
        nearest descriptor among those whose own nearest keypoint it is (exact: one
        matrix product against all of them); it votes
        ``exp(-((d - d_1) / h)^2)`` for a cloud whose best such is at ``d`` (``d_1``
        its nearest descriptor anywhere, mutual or not, ``h`` VOTE_SHARPNESS times
        the median ``d_1``), 1 where it is that nearest, nothing to a cloud where
        no descriptor has it as nearest keypoint: a flat face's keypoint is about
        as near to every cloud and adds about the same to all, and a descriptor
        that is the nearest of many alike keypoints (a scan's flat faces) counts
        for one of them only.  Measured by bench/vote_recall.py (42 single views,
        1,000 clouds): one descriptor of a thin gear variant was the nearest of 84
        of a flange view's 256 keypoints, and that gear voted first for gear,
        flange and slotted-plate views; the right part among the 4 best-voted for
        19 of the 42 before, 27 mutual.  Clouds that cannot hold the scan get
        none: a smaller :func:`diameter` or a smaller :func:`width` (the scan's
        trimmed, WIDTH_TRIM; both with CONTAINMENT_SLACK, the width also with one
        scan sample spacing of noise); nor do those in ``exclude``."""
        v = np.zeros(len(self.keys))
        if not self.keys or not query.descriptors:
            return v
        step, Q = next(iter(query.descriptors.items()))
        got = self._stack(step)
        if got is None or Q.shape[0] == 0:
            return v
        D, starts = got
        owners = np.asarray(self._by_step[step])
        # the clouds that may hold the scan, before anything is relative to the best
        # (the scan itself, in the library, would be every keypoint's exact match)
        ex = set(exclude)
        # the width's slack: the thinnest part of bench/scans.py (a slotted plate, 5
        # sample spacings of its scan thick) measured 0.85 of its scans' noisy width
        q_width = query.width(WIDTH_TRIM) - query.sample_spacing
        allowed = (
            (self.diameters[owners] * CONTAINMENT_SLACK >= query.diameter)
            & (np.diff(np.append(starts, D.shape[0])) > 0)
            & (self.widths[owners] * CONTAINMENT_SLACK >= q_width)
            & np.array([self.keys[i] not in ex for i in owners.tolist()], dtype=bool)
        )
        if not allowed.any():
            return v
        keep = np.flatnonzero(allowed)
        owners = owners[keep]
        # unit rows (or zero ones): |q - d|^2 = |q|^2 + |d|^2 - 2 q.d, and the best
        # match in a cloud is its largest q.d where both are unit.  Mutual: a cloud's
        # descriptor is a match only for the scan keypoint it is nearest to, so that
        # one descriptor cannot vote for its cloud for many keypoints (the hubs of
        # VOTE_SHARPNESS's comment)
        ends = np.append(starts[1:], D.shape[0])
        best = np.full((keep.shape[0], Q.shape[0]), -np.inf, dtype=np.float32)
        nearest = np.full(Q.shape[0], -np.inf, dtype=np.float32)
        QT = np.ascontiguousarray(Q.T)
        # the allowed clouds' rows only, run by run of consecutive allowed clouds (a
        # slice of D: no copy), in products of at most VOTE_CHUNK_ROWS rows; a row's
        # similarities do not depend on the rows multiplied with it (the same bits
        # in any slice)
        for run in np.split(np.arange(keep.shape[0]), np.flatnonzero(np.diff(keep) != 1) + 1):
            r0, r1 = int(starts[keep[run[0]]]), int(ends[keep[run[-1]]])
            cloud = np.repeat(run, ends[keep[run]] - starts[keep[run]])  # a row's, in best
            for a in range(r0, r1, VOTE_CHUNK_ROWS):
                b = min(a + VOTE_CHUNK_ROWS, r1)
                S = D[a:b] @ QT  # a descriptor a row
                # d_1 over the allowed clouds only (the excluded scan itself would be
                # every keypoint's exact match)
                np.maximum(nearest, S.max(axis=0), out=nearest)
                kp = S.argmax(axis=1)  # ties: the first keypoint
                np.maximum.at(best, (cloud[a - r0 : b - r0], kp), S[np.arange(b - a), kp])
        best = best.T
        qn = np.einsum("ij,ij->i", Q, Q)[:, None]
        dist = np.sqrt(np.maximum(qn + 1.0 - 2.0 * best, 0.0))
        # d_1: the keypoint's nearest descriptor in any allowed cloud, mutual or not
        d1 = np.sqrt(np.maximum(qn + 1.0 - 2.0 * nearest[:, None], 0.0))
        h = max(VOTE_SHARPNESS * float(np.median(d1)), 1e-6)
        np.add.at(v, owners, np.exp(-(((dist - d1) / h) ** 2)).sum(axis=0))
        return v

    def shortlist(
        self, query: IndexEntry, n: int, *, exclude: Iterable[str] = ()
    ) -> list[tuple[str, float]]:
        """The ``n`` best-voted clouds with votes, most first (ties by key); only
        clouds with at least one vote."""
        v = self.votes(query, exclude)
        order = np.lexsort((np.arange(v.shape[0]), -v))[: max(int(n), 0)]
        return [(self.keys[i], float(v[i])) for i in order.tolist() if v[i] > 0]


@dataclass(frozen=True)
class CoarsePose:
    """``x_model = rotation @ x_scan + translation``; ``overlap``: fraction of the scan's
    keypoints within two sample spacings of the model's sample under it."""

    rotation: np.ndarray
    translation: np.ndarray
    overlap: float


@dataclass(frozen=True)
class _Draws:
    """The scan's side of :func:`coarse_poses`, the same for every model it is posed
    on: its keypoints twice (each with its two descriptor matches), and the drawn
    triplets whose three scan edges are longer than the minimum, in draw order,
    with those edges' lengths (``la[:, e]``: edge ``(u, v)``, ``(v, w)``, ``(u, w)``
    for ``e`` = 0, 1, 2)."""

    pa: np.ndarray
    tri: np.ndarray
    la: np.ndarray


def _draws(query: IndexEntry, step: int) -> _Draws:
    got = query._draws.get(step)
    if got is not None:
        return got
    n = query.descriptors[step].shape[0]
    pa = query.keypoints[np.repeat(np.arange(n), 2)]
    rng = np.random.default_rng(RANSAC_SEED)
    tri = rng.integers(0, 2 * n, size=(RANSAC_TRIALS, 3))
    # match m's scan point is keypoint m // 2: the distances of the keypoints once
    # (cdist's value of a pair of points does not depend on the other rows)
    D = cdist(query.keypoints[:n], query.keypoints[:n])
    h = tri // 2
    la = np.stack([D[h[:, 0], h[:, 1]], D[h[:, 1], h[:, 2]], D[h[:, 0], h[:, 2]]], axis=1)
    long = np.flatnonzero((la > 3.0 * query.sample_spacing).all(axis=1))
    return query._draws.setdefault(step, _Draws(pa, tri[long], la[long]))


def coarse_poses(query: IndexEntry, model: IndexEntry, n: int = 8) -> list[CoarsePose]:
    """RANSAC over triplets of descriptor matches between a scan and one model.

    Each scan keypoint is matched to its two nearest model keypoints in descriptor
    space (at the scan's radius, which the model has when it was shortlisted); of
    RANSAC_TRIALS triplets (fixed seed), the first RANSAC_HYPOTHESES whose edge
    lengths agree within 10 % give rigid poses; the 16 that confirm the most
    matches are scored by the fraction of scan keypoints they land on the model's
    sample.

    ``n`` = 8: with 4, a single view of the L-bracket family (seed 11 of
    tests/core/test_pose_accuracy.py) had no start within 40 degrees of its pose
    and was registered 19 degrees off; the 5th-8th starts cost ~10 % more
    registration time.

    The scan's side (its draws and their edge lengths) is computed once per query
    entry, and a model's edges only for the draws still standing: a query poses 12
    models (:data:`hks.partial.CHECKED`), 12 -> 7 ms CPU each, the same poses.

    Returns
    -------
    list of CoarsePose
        The ``n`` best by that fraction, best first (ties by hypothesis); empty
        when the model has no descriptors at the scan's radius.
    """
    from .registration import _kabsch  # the batched Kabsch of the full registration

    if not query.descriptors:
        return []
    step, Q = next(iter(query.descriptors.items()))
    M = model.descriptors.get(step)
    if M is None or Q.shape[0] < 3 or M.shape[0] < 3:
        return []
    # (a model's descriptor tree is not kept: 0.06 ms to build, 69 kB to keep)
    _, nb = cKDTree(M).query(Q, k=2)
    cj = np.asarray(nb).ravel()
    draws = _draws(query, step)
    pa, pb = draws.pa, model.keypoints[cj]
    # which drawn triplets keep their edges' lengths (a rigid triplet), edge by edge
    # on the ones still standing (3,000 draws left a two-view scan of an ABC part
    # with 5 agreeing triplets, none near its pose: the registration ended 75
    # degrees off); the scan edges' minimum length was checked by _draws
    Dm = cdist(model.keypoints, model.keypoints)
    live = np.arange(draws.tri.shape[0])
    for e, (a, b) in enumerate(((0, 1), (1, 2), (0, 2))):
        la = draws.la[live, e]
        lb = Dm[cj[draws.tri[live, a]], cj[draws.tri[live, b]]]
        live = live[np.abs(la - lb) <= 0.1 * np.maximum(la, lb)]
    tri = draws.tri[live[:RANSAC_HYPOTHESES]]
    if tri.shape[0] == 0:
        return []
    A, B = pa[tri], pb[tri]
    R, t = _kabsch(A, B)
    gate = 2.0 * max(model.sample_spacing, query.sample_spacing)
    # descriptor-match inliers rank the hypotheses cheaply; the best few are scored
    # by how many scan keypoints land on the model's surface (one KD-tree query)
    X = np.einsum("hij,nj->hni", R, pa) + t[:, None]
    inl = (np.linalg.norm(X - pb[None], axis=2) < gate).sum(axis=1)
    best = np.argsort(-inl, kind="stable")[:16].tolist()
    kp = query.keypoints
    d, _ = model.tree().query(np.concatenate([kp @ R[h].T + t[h] for h in best]))
    on = np.mean(d.reshape(len(best), kp.shape[0]) < gate, axis=1)
    scored = sorted((-float(on[i]), h) for i, h in enumerate(best))
    return [CoarsePose(R[h], t[h], -ov) for ov, h in scored[: max(int(n), 0)]]
