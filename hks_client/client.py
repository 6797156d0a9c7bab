"""A typed client of hks-service (HTTP API v1) on httpx.

>>> from hks_client import HKSClient
>>> with HKSClient("http://127.0.0.1:8000", api_key="...") as c:     # doctest: +SKIP
...     created = c.upload("part.ply", name="part-17", params={"n_eigenpairs": 60})
...     job = c.wait(created.job_id, timeout=600)
...     hks = c.signature(created.cloud_id)           # (n_points, n_times) float64
...     top = c.maxima(created.cloud_id, limit=8).maxima

Every error answer raises a subclass of :class:`~hks_client.errors.APIError`
built from the problem+json body; no answer at all raises
:class:`~hks_client.errors.TransportError`.
"""

from __future__ import annotations

import io
import json
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any, TypeVar

import httpx
import numpy as np
from pydantic import BaseModel, ValidationError

from api_schemas.analysis import EmbeddingMethod, MatchMode
from api_schemas.jobs import JobStatus
from api_schemas.problems import Problem
from api_schemas.results import MaximaKind

from .errors import (
    InvalidInput,
    JobCanceled,
    JobFailed,
    TransportError,
    WaitTimeout,
    error_from_response,
)
from .wire import (
    AnalysisParams,
    Classification,
    Cloud,
    CloudCreated,
    CloudLabels,
    CloudList,
    CloudSummary,
    Comparison,
    Embedding,
    Health,
    Highlights,
    Job,
    Maxima,
    Readiness,
    Segments,
    Similar,
    Similarity,
)

__all__ = ["API_KEY_ENV", "DEFAULT_SERVER", "HKSClient"]

DEFAULT_SERVER = "http://127.0.0.1:8000"
API_KEY_ENV = "HKS_API_KEY"
API_KEY_HEADER = "X-API-Key"

M = TypeVar("M", bound=BaseModel)
Source = str | os.PathLike[str] | bytes | IO[bytes]


def _csv(values: Sequence[float] | Sequence[int] | None) -> str | None:
    return None if values is None else ",".join(str(v) for v in values)


def _checked_params(params: Mapping[str, Any]) -> AnalysisParams:
    """``params`` as AnalysisParams, or :class:`InvalidInput` as the server would say it
    (``errors`` with ``loc`` ``["params", key]``), before anything is uploaded."""
    try:
        return AnalysisParams.model_validate(dict(params))
    except ValidationError as e:
        errors = [
            {"loc": ["params", *err["loc"]], "msg": err["msg"], "type": err["type"]}
            for err in e.errors()
        ]
        first = errors[0]
        detail = f"{'.'.join(map(str, first['loc']))}: {first['msg']}"
        problem = Problem.model_validate(
            {
                "type": "urn:hks:problem:invalid-input",
                "title": "Unprocessable Entity",
                "status": 422,
                "detail": detail,
                "errors": errors,
            }
        )
        raise InvalidInput(problem) from None


class HKSClient:
    """Client of one server.

    Parameters
    ----------
    base_url : str
        The server, e.g. ``http://127.0.0.1:8000`` (no ``/v1``).
    api_key : str, optional
        Sent as ``X-API-Key``; default: the ``HKS_API_KEY`` environment variable.
    timeout : float
        Seconds for each HTTP request (connect, read, write).
    http : httpx.Client, optional
        Use this client instead of making one (tests pass an app's
        ``TestClient``; anything else: proxies, TLS settings).  Not closed by
        :meth:`close`.
    """

    def __init__(
        self,
        base_url: str = DEFAULT_SERVER,
        *,
        api_key: str | None = None,
        timeout: float = 30.0,
        http: httpx.Client | None = None,
    ) -> None:
        key = api_key if api_key is not None else os.environ.get(API_KEY_ENV) or None
        self._headers = {API_KEY_HEADER: key} if key else {}
        self._own = http is None
        self._http = http or httpx.Client(base_url=base_url.rstrip("/"), timeout=timeout)
        self.base_url = str(self._http.base_url).rstrip("/")

    # ------------------------------------------------------------------ plumbing

    def close(self) -> None:
        if self._own:
            self._http.close()

    def __enter__(self) -> HKSClient:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def request(
        self,
        method: str,
        path: str,
        *,
        params: Mapping[str, Any] | None = None,
        **kwargs: Any,
    ) -> httpx.Response:
        """One request; error answers raise typed errors, no answer ``TransportError``."""
        clean = {k: v for k, v in (params or {}).items() if v is not None}
        headers = {**self._headers, **kwargs.pop("headers", {})}
        try:
            r = self._http.request(method, path, params=clean, headers=headers, **kwargs)
        except httpx.TransportError as e:
            raise TransportError(f"no answer from {self.base_url}: {e}") from e
        if r.status_code >= 400:
            raise error_from_response(r)
        return r

    def _model(self, model: type[M], method: str, path: str, **kwargs: Any) -> M:
        return model.model_validate(self.request(method, path, **kwargs).json())

    # ------------------------------------------------------------------ operations

    def health(self) -> Health:
        return self._model(Health, "GET", "/healthz")

    def ready(self) -> Readiness:
        return self._model(Readiness, "GET", "/readyz")

    def upload(
        self,
        source: Source,
        *,
        name: str | None = None,
        params: AnalysisParams | Mapping[str, Any] | None = None,
        filename: str | None = None,
        idempotency_key: str | None = None,
    ) -> CloudCreated:
        """Upload a point-cloud file (a path, bytes or a binary file object); 202 -> ids.

        ``params`` are validated here first (``AnalysisParams``), so a typo fails
        before the upload.  ``filename`` defaults to the path's name (the server
        uses its extension to tell text formats apart).
        """
        form: dict[str, str] = {}
        if name is not None:
            form["name"] = name
        if params is not None:
            p = params if isinstance(params, AnalysisParams) else _checked_params(params)
            form["params"] = json.dumps(p.model_dump(exclude_defaults=True))
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        if isinstance(source, bytes):
            fh: IO[bytes] = io.BytesIO(source)
            fname, own = filename or "upload", False
        elif isinstance(source, str | os.PathLike):
            fh = open(source, "rb")  # noqa: SIM115 - closed below
            fname, own = filename or Path(source).name, True
        else:
            fh, own = source, False
            fname = filename or Path(str(getattr(source, "name", "upload"))).name
        try:
            r = self.request(
                "POST",
                "/v1/clouds",
                files={"file": (fname, fh, "application/octet-stream")},
                data=form,
                headers=headers,
            )
        finally:
            if own:
                fh.close()
        return CloudCreated.model_validate(r.json())

    def job(self, job_id: str) -> Job:
        return self._model(Job, "GET", f"/v1/jobs/{job_id}")

    def cancel(self, job_id: str) -> Job:
        return self._model(Job, "DELETE", f"/v1/jobs/{job_id}")

    def wait(
        self,
        job_id: str,
        *,
        timeout: float | None = 600.0,
        poll: float = 0.5,
        on_progress: Callable[[Job], None] | None = None,
    ) -> Job:
        """Poll until the job ends; return it if it succeeded.

        Raises :class:`JobFailed` / :class:`JobCanceled` when it ended otherwise,
        :class:`WaitTimeout` when ``timeout`` seconds passed first (``None``:
        wait for ever).  ``on_progress`` sees every poll's job.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        delay = min(0.05, poll)
        while True:
            job = self.job(job_id)
            if on_progress is not None:
                on_progress(job)
            if job.status == JobStatus.SUCCEEDED:
                return job
            if job.status == JobStatus.FAILED:
                raise JobFailed(job)
            if job.status == JobStatus.CANCELED:
                raise JobCanceled(job)
            if deadline is not None and time.monotonic() >= deadline:
                raise WaitTimeout(job, timeout or 0.0)
            left = float("inf") if deadline is None else deadline - time.monotonic()
            time.sleep(max(0.0, min(delay, left)))
            delay = min(poll, delay * 2)  # quick first polls, then every ``poll`` s

    def cloud(self, cloud_id: str) -> Cloud:
        return self._model(Cloud, "GET", f"/v1/clouds/{cloud_id}")

    def parts(
        self, cloud_id: str, *, timeout: float | None = 600.0, poll: float = 0.5
    ) -> list[Cloud]:
        """The clouds to query for an upload, once analysed: the parts of a scan
        uploaded with ``keep_parts="separate"`` (largest first, each waited for), or
        the cloud itself for any other upload.

        Waits for the upload's job, then for each part's (``timeout`` for each);
        raises :class:`JobFailed` like :meth:`wait` when one did not succeed.
        """
        first = self.cloud(cloud_id)
        self.wait(first.job_id, timeout=timeout, poll=poll)
        scan = self.cloud(cloud_id)
        if scan.parts is None:
            return [scan]
        out = []
        for part in scan.parts:
            self.wait(part.job_id, timeout=timeout, poll=poll)
            out.append(self.cloud(part.cloud_id))
        return out

    def clouds(self, *, limit: int = 50, cursor: str | None = None) -> CloudList:
        """One page of the cloud list; see :meth:`iter_clouds` for all of them."""
        return self._model(
            CloudList, "GET", "/v1/clouds", params={"limit": limit, "cursor": cursor}
        )

    def iter_clouds(self, *, page_size: int = 100) -> Iterator[CloudSummary]:
        cursor: str | None = None
        while True:
            page = self.clouds(limit=page_size, cursor=cursor)
            yield from page.data
            if not page.next_cursor:
                return
            cursor = page.next_cursor

    def delete_cloud(self, cloud_id: str) -> None:
        self.request("DELETE", f"/v1/clouds/{cloud_id}")

    def signature(
        self,
        cloud_id: str,
        *,
        scales: Sequence[int] | None = None,
        times: Sequence[float] | None = None,
    ) -> np.ndarray:
        """HKS values, float64 of shape (n_points, n_selected_times), fetched as .npy.

        Default: every stored scale; the times are ``cloud(cloud_id).times``.
        """
        r = self.request(
            "GET",
            f"/v1/clouds/{cloud_id}/signature",
            params={"format": "npy", "scales": _csv(scales), "times": _csv(times)},
        )
        arr: np.ndarray = np.load(io.BytesIO(r.content), allow_pickle=False)
        return arr

    def points(self, cloud_id: str) -> tuple[np.ndarray, np.ndarray]:
        """Cleaned points (n, 3) in the file's coordinates and their input rows (n,)."""
        r = self.request("GET", f"/v1/clouds/{cloud_id}/points", params={"format": "npy"})
        rec = np.load(io.BytesIO(r.content), allow_pickle=False)
        return np.asarray(rec["xyz"], dtype=np.float64), np.asarray(rec["input_index"])

    def maxima(
        self,
        cloud_id: str,
        *,
        scale: int | None = None,
        t: float | None = None,
        kind: MaximaKind | str = MaximaKind.ONE_RING,
        limit: int = 100,
    ) -> Maxima:
        return self._model(
            Maxima,
            "GET",
            f"/v1/clouds/{cloud_id}/maxima",
            params={"scale": scale, "t": t, "kind": str(MaximaKind(kind)), "limit": limit},
        )

    def similar(self, cloud_id: str, *, limit: int = 10, **params: Any) -> Similar:
        """Stored clouds nearest this one, nearest first (``mode="partial"`` and other
        query parameters of the server pass through)."""
        return self._model(
            Similar,
            "GET",
            f"/v1/clouds/{cloud_id}/similar",
            params={"limit": limit, **params},
        )

    def similarity(
        self,
        a: str,
        b: str,
        *,
        mode: MatchMode | str = MatchMode.GLOBAL,
        scale_invariant: bool = False,
    ) -> Similarity:
        """Distance of two clouds (``global`` or ``partial``) and their correspondences.

        ``distance`` is None when a side has no features (partial mode)."""
        body = {"a": a, "b": b, "mode": str(MatchMode(mode)), "scale_invariant": scale_invariant}
        return self._model(Similarity, "POST", "/v1/similarity", json=body)

    def segments(self, cloud_id: str, **params: Any) -> Segments:
        """Per-point segment labels and the segments (extra query parameters pass through)."""
        return self._model(Segments, "GET", f"/v1/clouds/{cloud_id}/segments", params=params)

    def highlights(
        self,
        cloud_id: str,
        *,
        t: float | None = None,
        scale: int | None = None,
        quantile: float = 0.9,
        interpolate: bool = False,
    ) -> Highlights:
        """Points whose HKS at ``t`` (or ``scale``) is above its ``quantile``."""
        return self._model(
            Highlights,
            "GET",
            f"/v1/clouds/{cloud_id}/highlights",
            params={
                "t": t,
                "scale": scale,
                "quantile": quantile,
                "interpolate": "true" if interpolate else "false",
            },
        )

    def labels(self, cloud_id: str) -> list[str]:
        """The cloud's labels."""
        return self._model(CloudLabels, "GET", f"/v1/clouds/{cloud_id}/labels").labels

    def set_labels(self, cloud_id: str, labels: Sequence[str]) -> list[str]:
        """Replace the cloud's labels (``[]`` clears them); returns them as stored
        (stripped, duplicates dropped)."""
        return self._model(
            CloudLabels, "PATCH", f"/v1/clouds/{cloud_id}", json={"labels": list(labels)}
        ).labels

    def classify(
        self, cloud_id: str, *, k: int = 5, scale_invariant: bool = False
    ) -> Classification:
        """A label for the cloud from its ``k`` nearest labelled clouds (None if none is)."""
        return self._model(
            Classification,
            "GET",
            f"/v1/clouds/{cloud_id}/classify",
            params={"k": k, "scale_invariant": "true" if scale_invariant else "false"},
        )

    def embedding(
        self,
        *,
        dim: int = 2,
        method: EmbeddingMethod | str = EmbeddingMethod.MDS,
        scale_invariant: bool = False,
        n_neighbors: int | None = None,
    ) -> Embedding:
        """Every library cloud placed in ``dim``-D from its global descriptor."""
        return self._model(
            Embedding,
            "GET",
            "/v1/embedding",
            params={
                "dim": dim,
                "method": str(EmbeddingMethod(method)),
                "scale_invariant": "true" if scale_invariant else "false",
                "n_neighbors": n_neighbors,
            },
        )

    def compare(
        self,
        scan: str,
        reference: str,
        *,
        tolerance: float | None = None,
        max_regions: int | None = None,
        pose: np.ndarray | Sequence[float] | None = None,
        refine: bool = True,
    ) -> Comparison:
        """Inspection: the scan registered on the reference part, its deviations
        (RMS, p95, max, fraction within ``tolerance``) and the regions out of
        tolerance; ``pose`` (4x4, x_ref = R x_scan + t) is an optional start."""
        flat = None if pose is None else np.asarray(pose, dtype=np.float64).ravel().tolist()
        return self._model(
            Comparison,
            "GET",
            f"/v1/clouds/{scan}/compare/{reference}",
            params={
                "tolerance": tolerance,
                "max_regions": max_regions,
                "pose": _csv(flat),
                "refine": "true" if refine else "false",
            },
        )

    def render_png(
        self,
        cloud_id: str,
        *,
        t: float | None = None,
        scale: int | None = None,
        maxima: bool = True,
        azimuth: float | None = None,
        elevation: float | None = None,
        width: int | None = None,
        height: int | None = None,
        compare: str | None = None,
    ) -> bytes:
        """The server's PNG picture of the cloud coloured by HKS (maxima marked), or
        with ``compare=<reference>`` its deviation map against that part."""
        r = self.request(
            "GET",
            f"/v1/clouds/{cloud_id}/render.png",
            params={
                "t": t,
                "scale": scale,
                "maxima": "true" if maxima else "false",
                "azimuth": azimuth,
                "elevation": elevation,
                "width": width,
                "height": height,
                "compare": compare,
            },
        )
        return r.content
