"""Errors on the wire: RFC 9457 problem details (application/problem+json)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

PROBLEM_MEDIA_TYPE = "application/problem+json"


class Problem(BaseModel):
    """``type, title, status, detail``; extensions (e.g. ``job_status``) may follow."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(default="about:blank", examples=["urn:hks:problem:result-not-ready"])
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
