"""HTTP routes, one module per concept of the contract.

The analysis issue adds ``similar``/``similarity``/``segments``/``render`` as
modules of their own and lists them in ``ROUTERS``.
"""

from __future__ import annotations

from fastapi import APIRouter

from . import clouds, health, jobs, maxima, results

ROUTERS: tuple[APIRouter, ...] = (
    clouds.router,
    jobs.router,
    results.router,
    maxima.router,
    health.router,
)
