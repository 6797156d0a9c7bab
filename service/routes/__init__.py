"""HTTP routes, one module per concept of the contract.

The analysis issue adds ``similar``/``similarity``/``segments``/``render`` as
modules of their own and lists them in ``ROUTERS``.
"""

from __future__ import annotations

from fastapi import APIRouter

from . import analysis, clouds, health, inspection, jobs, maxima, render, results, viewer

ROUTERS: tuple[APIRouter, ...] = (
    clouds.router,
    jobs.router,
    results.router,
    maxima.router,
    analysis.router,
    analysis.root_router,
    inspection.router,
    render.router,
    viewer.router,
    health.router,
)
