"""HTTP routes, one module per concept of the contract.

``clouds`` (upload, list, delete), ``jobs``, ``results`` (points, signature),
``maxima`` (one-ring and persistent), ``highlights``, ``segments``, ``labels``,
``similarity`` (similar, similarity), ``embedding``, ``classify``, ``render``,
``viewer`` and ``health``.  Handlers read what the worker stored
(``jobs.artifacts``); the few that compute call documented core functions (see
the README's "Where the numerics run").
"""

from __future__ import annotations

from fastapi import APIRouter

from . import (
    classify,
    clouds,
    embedding,
    health,
    highlights,
    inspection,
    jobs,
    labels,
    maxima,
    render,
    results,
    segments,
    similarity,
    viewer,
)

ROUTERS: tuple[APIRouter, ...] = (
    clouds.router,
    jobs.router,
    results.router,
    maxima.router,
    highlights.router,
    segments.router,
    labels.router,
    similarity.router,
    similarity.root_router,
    embedding.root_router,
    classify.router,
    inspection.router,
    render.router,
    viewer.router,
    health.router,
)
