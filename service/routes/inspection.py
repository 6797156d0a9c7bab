"""``GET /v1/clouds/{scan}/compare/{reference}``: inspection of a scan against a part."""

from __future__ import annotations

import io
import math
from enum import StrEnum
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from api_schemas.inspection import Comparison, DeviationRegion, Registration
from hks.feature_sets import FeatureSet
from hks.inspection import summarize
from jobs.artifacts import Artifact

from ..comparisons import Compared, default_tolerance, get_comparisons, parse_pose
from ..errors import InvalidInput, responses
from ..library_cache import FeaturesUnavailable
from ..state import AppState, State
from ..views import cloud_offset, no_artifact

router = APIRouter(prefix="/v1/clouds", tags=["inspection"])

NPY = "application/x-npy"
DEVIATION_RECORD = np.dtype([("xyz", "<f8", (3,)), ("deviation", "<f8"), ("input_index", "<i8")])


class CompareFormat(StrEnum):
    JSON = "json"
    NPY = "npy"


POSE_DOC = (
    "Optional initial pose, 16 (4x4 row-major) or 12 (3x4) comma-separated numbers "
    "mapping the scan's coordinates onto the reference's (x_ref = R x_scan + t). "
    "Without it the scan is registered through its HKS features."
)


def compare(
    request: Request,
    state: AppState,
    scan_id: str,
    reference_id: str,
    *,
    pose: np.ndarray | None = None,
    refine: bool = True,
) -> Compared:
    """The cached comparison (``service.comparisons``), registering through the
    library cache's feature sets; shared by render.png and the viewer."""

    def features(cloud_id: str) -> FeatureSet:
        try:
            return state.library.features(state.store, cloud_id)
        except FeaturesUnavailable:
            raise no_artifact(cloud_id, "feature set") from None

    return get_comparisons(request).compare(
        state,
        features,
        scan_id,
        reference_id,
        pose=pose,
        refine=refine,
    )


@router.get(
    "/{cloud_id}/compare/{reference_id}",
    response_model=Comparison,
    responses={**responses(404, 409, 422), 200: {"content": {NPY: {}}}},
)
def get_comparison(
    cloud_id: str,
    reference_id: str,
    request: Request,
    state: State,
    tolerance: Annotated[
        float | None,
        Query(
            gt=0,
            description="Deviation allowed, in the uploads' units "
            "(default: 0.5 % of the reference's bounding-box diagonal).",
        ),
    ] = None,
    max_regions: Annotated[int, Query(ge=0, le=1000, description="Regions listed.")] = 20,
    pose: Annotated[str | None, Query(description=POSE_DOC)] = None,
    refine: Annotated[bool, Query(description="Polish the pose by ICP.")] = True,
    format: Annotated[
        CompareFormat,
        Query(
            description="npy: one record per analysed scan point: xyz (in the reference's "
            "coordinates, posed), deviation, input_index."
        ),
    ] = CompareFormat.JSON,
) -> Response | Comparison:
    """Register the scan on the reference and measure the signed deviation of every
    analysed scan point from it (positive outside): to the reference's triangle
    mesh for a mesh upload, else to the fitted local surface of its points.

    Returns RMS, mean, p95 and max of the deviations, the fraction within
    ``tolerance`` and the out-of-tolerance regions (connected on the scan's kNN
    graph, same sign, at least 4 points), largest area first.  Computed on the
    first request for a pair (seconds for 50k points), then cached.
    """
    if tolerance is not None and not math.isfinite(tolerance):
        raise InvalidInput("tolerance must be a finite positive number.")
    c = compare(request, state, cloud_id, reference_id, pose=parse_pose(pose), refine=refine)
    o_ref = cloud_offset(c.reference)
    if format == CompareFormat.NPY:
        rec = np.empty(c.posed.shape[0], dtype=DEVIATION_RECORD)
        rec["xyz"] = c.posed + o_ref
        rec["deviation"] = c.deviation
        rec["input_index"] = state.store.open_array(cloud_id, Artifact.INPUT_INDEX)
        buf = io.BytesIO()
        np.save(buf, rec)
        return Response(buf.getvalue(), media_type=NPY)
    tol = float(tolerance) if tolerance is not None else default_tolerance(c.reference)
    scan = c.scan.cloud_id
    areas = np.asarray(state.store.open_array(scan, Artifact.MASS))
    neighbors = np.asarray(state.store.open_array(scan, Artifact.NEIGHBORS))
    s = summarize(c.posed, c.deviation, tol, neighbors, areas=areas)
    return Comparison(
        scan=cloud_id,
        reference=reference_id,
        reference_kind=c.kind,
        tolerance=tol,
        registration=Registration(
            source=c.source,
            refined=c.refined,
            pose=c.pose_input().tolist(),
            residual=c.residual,
        ),
        n_points=s.n_points,
        rms=s.rms,
        mean=s.mean,
        p95=s.p95,
        max=s.max,
        within_tolerance=s.within_tolerance,
        n_regions=s.n_regions,
        isolated_points=s.isolated_points,
        regions=[
            DeviationRegion(
                centre=(g.centre + o_ref).tolist(),
                peak=(g.peak + o_ref).tolist(),
                n_points=int(g.points.size),
                area=g.area,
                mean_deviation=g.mean_deviation,
                max_deviation=g.max_deviation,
            )
            for g in s.regions[:max_regions]
        ],
    )
