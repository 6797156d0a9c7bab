"""Comparisons of a scan with a reference, computed on request and cached per process.

What ``GET /v1/clouds/{scan}/compare/{ref}``, ``render.png?compare=`` and the
viewer's match view share: the pose (HKS feature registration of the stored
feature sets, or the client's ``pose``, then trimmed point-to-plane ICP against
the reference's points and normals) and the signed deviation of every
analysed scan point (``hks.inspection``): to the reference's triangle mesh when
it has one (``Artifact.MESH_FACES``, the triangles of a mesh upload over its
analysed vertices), else to the fitted local surface of its points.

The work is bounded by the scan's analysed points (at most ``MAX_POINTS``):
2 s for a 50k-point scan against a 50k-point reference on a loaded 2-core
machine (``bench/compare_service.py``), nearly all of it the core's.  The
result does not depend on the tolerance, so the last ``CACHE_SIZE``
comparisons are kept (keyed by scan, reference, pose and refine) and every
tolerance, picture and page of the same pair reuses them; prepared reference
surfaces (KD-tree or BVH) are kept the same way.  Cloud ids are never reused,
so an entry cannot go stale; a deleted cloud is refused (404) before the cache
is looked at.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import Request

from api_schemas.inspection import DEFAULT_TOLERANCE_FRACTION, PoseSource, ReferenceKind
from hks.errors import HKSError
from hks.feature_sets import FeatureSet
from hks.inspection import MeshSurface, PointSurface, refine_pose
from hks.normals import oriented_normals
from hks.registration import register
from jobs.artifacts import Artifact
from jobs.errors import ArtifactMissing
from jobs.records import CloudRecord
from jobs.store import ArtifactStore

from .errors import InvalidInput, ResultUnavailable
from .state import AppState
from .views import cloud_offset, ready_cloud

CACHE_SIZE = 4
#: the ICP gate in the larger of the two clouds' spacings
GATE_SPACINGS = 3.0


@dataclass(frozen=True)
class Compared:
    """One scan posed on one reference, with the deviation of every scan point.

    ``rotation``/``translation`` map the scan's analysed (centred) frame onto the
    reference's; ``posed`` are the scan's points in the reference's centred frame.
    """

    scan: CloudRecord
    reference: CloudRecord
    kind: ReferenceKind
    source: PoseSource
    refined: bool
    rotation: np.ndarray
    translation: np.ndarray
    residual: float
    posed: np.ndarray
    deviation: np.ndarray

    def pose_input(self) -> np.ndarray:
        """The 4x4 pose in the uploads' coordinates (x_ref = R x_scan + t)."""
        o_s, o_r = cloud_offset(self.scan), cloud_offset(self.reference)
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.translation - self.rotation @ o_s + o_r
        return T


def diagonal(rec: CloudRecord) -> float:
    bbox = (rec.summary or {}).get("bbox") or {}
    lo, hi = np.asarray(bbox.get("min", [0, 0, 0])), np.asarray(bbox.get("max", [0, 0, 0]))
    return float(np.linalg.norm(hi - lo))


def default_tolerance(reference: CloudRecord) -> float:
    """``DEFAULT_TOLERANCE_FRACTION`` (0.5 %) of the reference's bounding-box diagonal."""
    return DEFAULT_TOLERANCE_FRACTION * diagonal(reference) or 1.0


def parse_pose(raw: str | None) -> np.ndarray | None:
    """``?pose=``: 16 (4x4 row-major) or 12 (3x4) comma-separated numbers of a rigid
    transform; 422 if it is anything else (not a rotation, a scale, NaN)."""
    if raw is None or raw == "":
        return None
    try:
        vals = [float(x) for x in raw.split(",")]
    except ValueError:
        raise InvalidInput("pose must be 16 (or 12) comma-separated numbers.") from None
    if len(vals) not in (12, 16) or not all(math.isfinite(v) for v in vals):
        raise InvalidInput("pose must be 16 (4x4 row-major) or 12 (3x4) finite numbers.")
    T = np.eye(4)
    T[: len(vals) // 4] = np.asarray(vals).reshape(-1, 4)
    R = T[:3, :3]
    if (
        np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9
        or np.abs(R @ R.T - np.eye(3)).max() > 1e-6
        or np.linalg.det(R) < 0
    ):
        raise InvalidInput("pose must be a rigid transform: a rotation (no scale) and a shift.")
    return T


class Comparisons:
    """Per API process: the last comparisons and prepared reference surfaces (LRU)."""

    def __init__(self, size: int = CACHE_SIZE) -> None:
        self._lock = threading.Lock()
        self._results: OrderedDict[tuple[Any, ...], Compared] = OrderedDict()
        self._surfaces: OrderedDict[str, tuple[ReferenceKind, Any]] = OrderedDict()
        self._size = size

    def _get(self, cache: OrderedDict[Any, Any], key: Any, make: Callable[[], Any]) -> Any:
        with self._lock:
            if key in cache:
                cache.move_to_end(key)
                return cache[key]
        value = make()  # outside the lock: other pairs need not wait
        with self._lock:
            cache[key] = value
            cache.move_to_end(key)
            while len(cache) > self._size:
                cache.popitem(last=False)
        return value

    def surface(self, store: ArtifactStore, ref: CloudRecord) -> tuple[ReferenceKind, Any]:
        return self._get(self._surfaces, ref.cloud_id, lambda: _surface(store, ref))

    def compare(
        self,
        state: AppState,
        features: Callable[[str], FeatureSet],
        scan_id: str,
        ref_id: str,
        *,
        pose: np.ndarray | None = None,
        refine: bool = True,
    ) -> Compared:
        """The comparison of two ready clouds (404 / 409 otherwise); ``features``
        gives a cloud's stored feature set (the routes' library cache)."""
        scan, ref = ready_cloud(state, scan_id), ready_cloud(state, ref_id)
        key = (scan_id, ref_id, None if pose is None else pose.tobytes(), refine)
        return self._get(
            self._results, key, lambda: self._compute(state, features, scan, ref, pose, refine)
        )

    def _compute(
        self,
        state: AppState,
        features: Callable[[str], FeatureSet],
        scan: CloudRecord,
        ref: CloudRecord,
        pose: np.ndarray | None,
        refine: bool,
    ) -> Compared:
        store = state.store
        kind, surface = self.surface(store, ref)
        scan_pts = np.asarray(store.open_array(scan.cloud_id, Artifact.POINTS))
        ref_pts = np.asarray(store.open_array(ref.cloud_id, Artifact.POINTS))
        ref_normals = reference_normals(store, ref)
        if pose is None:
            try:
                fs, fr = features(scan.cloud_id), features(ref.cloud_id)
            except ResultUnavailable as e:
                raise ResultUnavailable(
                    f"{e.detail} Without feature sets the scan cannot be registered: "
                    "give ?pose= (x_ref = R x_scan + t)."
                ) from None
            reg = register(fs, fr)
            if not math.isfinite(reg.residual):
                raise ResultUnavailable(
                    f"Cloud {scan.cloud_id!r} could not be registered on {ref.cloud_id!r} "
                    "(too few HKS features on one of them): give ?pose=."
                )
            R, t, source = reg.rotation, reg.translation, PoseSource.FEATURES
        else:
            # the client's pose is in the uploads' coordinates: into the centred frames
            R = pose[:3, :3]
            t = pose[:3, 3] + R @ cloud_offset(scan) - cloud_offset(ref)
            source = PoseSource.GIVEN
        spacing = max(_spacing(scan), _spacing(ref))
        gate = GATE_SPACINGS * spacing
        tree = surface.tree if isinstance(surface, PointSurface) else None
        if refine:
            R, t, residual = refine_pose(scan_pts, ref_pts, ref_normals, R, t, gate=gate, tree=tree)
        else:
            _, _, residual = refine_pose(
                scan_pts, ref_pts, ref_normals, R, t, gate=gate, iterations=0, tree=tree
            )
        posed = scan_pts @ R.T + t
        if kind == ReferenceKind.MESH:
            deviation = surface.signed_distance(posed)[0]
        else:
            deviation = surface.signed_distance(posed)
        return Compared(
            scan=scan,
            reference=ref,
            kind=kind,
            source=source,
            refined=refine,
            rotation=R,
            translation=t,
            residual=residual,
            posed=posed,
            deviation=deviation,
        )


def _spacing(rec: CloudRecord) -> float:
    s = (rec.summary or {}).get("spacing")
    return float(s) if s and math.isfinite(s) and s > 0 else 0.01 * (diagonal(rec) or 1.0)


def reference_normals(store: ArtifactStore, rec: CloudRecord) -> np.ndarray:
    """The stored oriented normals, or (a cloud analysed before they were stored)
    computed now."""
    try:
        return np.asarray(store.open_array(rec.cloud_id, Artifact.NORMALS), dtype=np.float64)
    except ArtifactMissing:
        return oriented_normals(np.asarray(store.open_array(rec.cloud_id, Artifact.POINTS)))


def _surface(store: ArtifactStore, ref: CloudRecord) -> tuple[ReferenceKind, Any]:
    pts = np.asarray(store.open_array(ref.cloud_id, Artifact.POINTS))
    try:
        faces: np.ndarray | None = np.asarray(store.open_array(ref.cloud_id, Artifact.MESH_FACES))
    except ArtifactMissing:
        faces = None
    try:
        if faces is not None:
            return ReferenceKind.MESH, MeshSurface(pts, faces)
        return ReferenceKind.POINTS, PointSurface(pts, reference_normals(store, ref))
    except HKSError as e:
        raise ResultUnavailable(
            f"Cloud {ref.cloud_id!r} cannot serve as a reference: {e.detail}"
        ) from None


def get_comparisons(request: Request) -> Comparisons:
    c: Comparisons | None = getattr(request.app.state, "hks_comparisons", None)
    if c is None:
        c = Comparisons()
        request.app.state.hks_comparisons = c
    return c
