"""Python client and ``hks`` command line of hks-service (HTTP API v1).

The errors the client raises are importable from here (``from hks_client import
InvalidInput, NotReady``); see :mod:`hks_client.errors` for the tree.
"""

from .client import HKSClient
from .errors import (
    APIError,
    BadRequest,
    Conflict,
    EndpointUnavailable,
    HKSClientError,
    InvalidInput,
    JobCanceled,
    JobFailed,
    NotFound,
    NotImplementedOnServer,
    NotReady,
    PayloadTooLarge,
    RateLimited,
    ServerError,
    TransportError,
    Unauthorized,
    UnsupportedMediaType,
    WaitTimeout,
)

__all__ = [
    "APIError",
    "BadRequest",
    "Conflict",
    "EndpointUnavailable",
    "HKSClient",
    "HKSClientError",
    "InvalidInput",
    "JobCanceled",
    "JobFailed",
    "NotFound",
    "NotImplementedOnServer",
    "NotReady",
    "PayloadTooLarge",
    "RateLimited",
    "ServerError",
    "TransportError",
    "Unauthorized",
    "UnsupportedMediaType",
    "WaitTimeout",
]
