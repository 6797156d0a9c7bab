"""Python client and ``hks`` command line of hks-service (HTTP API v1)."""

from .client import HKSClient
from .errors import (
    APIError,
    HKSClientError,
    JobCanceled,
    JobFailed,
    NotFound,
    NotReady,
    TransportError,
    WaitTimeout,
)

__all__ = [
    "APIError",
    "HKSClient",
    "HKSClientError",
    "JobCanceled",
    "JobFailed",
    "NotFound",
    "NotReady",
    "TransportError",
    "WaitTimeout",
]
