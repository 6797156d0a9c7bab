"""``python -m service.serve --factory service.app:app_from_env --host H --port P``: one
API process (the arguments of ``uvicorn`` it needs, the same spelling).

uvicorn over ``service.app:app_from_env`` with an HTTP protocol that bounds the
request line and the headers while they arrive (uvicorn's httptools protocol
keeps a URL or a header block of any size in memory; h11's bound,
``h11_max_incomplete_event_size``, is set too for when httptools is missing).
``service.run.api_command`` starts the API this way.

BLAS runs single-threaded in the API process (:func:`single_blas_thread`): its
parallelism is the requests (``HEAVY_QUERY_WORKERS``) and the registrations of a
partial query (``hks.partial.VERIFY_THREADS``).  OpenBLAS' own threads on top of
those spin on cores that other threads need: the vote of a partial query at 1,000
clouds (one 175k x 33 by 33 x 256 product) cost 0.16 s CPU with 2 BLAS threads,
0.06-0.1 s with one, on a 2-core machine; the answers are the same bits (a
product's entries do not depend on how OpenBLAS splits the rows).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys
from typing import Any

import uvicorn

from .limits import MAX_HEADER_BYTES, SERVER_MAX_URL_BYTES, problem_json

log = logging.getLogger(__name__)


def _refusal(status: int, reason: bytes, detail: str, slug: str) -> bytes:
    body = problem_json(status, detail, slug)
    return (
        b"HTTP/1.1 %d %s\r\ncontent-type: application/problem+json\r\n"
        b"content-length: %d\r\nconnection: close\r\n\r\n" % (status, reason, len(body))
    ) + body


def bounded_protocol() -> type[asyncio.Protocol]:
    """uvicorn's httptools protocol with bounds on the URL and the header bytes."""
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    class BoundedHttpToolsProtocol(HttpToolsProtocol):
        _header_bytes = 0
        _refused = False

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._header_bytes = 0

        def _refuse(self, status: int, reason: bytes, detail: str, slug: str) -> None:
            if not self._refused:
                self._refused = True
                self.transport.write(_refusal(status, reason, detail, slug))
                self.transport.close()

        def data_received(self, data: bytes) -> None:
            if self._refused:  # the rest of a refused request: dropped unread
                return
            super().data_received(data)

        def on_url(self, url: bytes) -> None:
            if len(self.url) + len(url) > SERVER_MAX_URL_BYTES:
                self._refuse(
                    414,
                    b"URI Too Long",
                    f"The request line is over {SERVER_MAX_URL_BYTES} bytes.",
                    "uri-too-long",
                )
                raise ValueError("URL too long")  # stops the parser (reported as its error)
            super().on_url(url)

        def on_header(self, name: bytes, value: bytes) -> None:
            self._header_bytes += len(name) + len(value) + 4
            if self._header_bytes > MAX_HEADER_BYTES:
                self._refuse(
                    431,
                    b"Request Header Fields Too Large",
                    f"The request headers are over {MAX_HEADER_BYTES} bytes.",
                    "headers-too-large",
                )
                raise ValueError("headers too large")
            super().on_header(name, value)

    return BoundedHttpToolsProtocol


def config_kwargs() -> dict[str, Any]:
    """What uvicorn needs besides host/port: the bounded protocol (h11 bounded as a fallback)."""
    try:
        import httptools  # noqa: F401
    except ImportError:
        return {"http": "h11", "h11_max_incomplete_event_size": MAX_HEADER_BYTES}
    return {"http": bounded_protocol(), "h11_max_incomplete_event_size": MAX_HEADER_BYTES}


#: the thread variables of the BLAS libraries numpy and scipy may load
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")


def single_blas_thread() -> None:
    """One BLAS thread for this process unless the environment says otherwise; only
    before numpy is loaded (OpenBLAS sizes its pool once, at load)."""
    if "numpy" in sys.modules:
        log.warning("numpy already loaded: BLAS keeps its own thread count")
        return
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")


def main(argv: list[str] | None = None) -> None:
    single_blas_thread()
    ap = argparse.ArgumentParser(prog="python -m service.serve")
    ap.add_argument("--factory", metavar="MODULE:CALLABLE", default="service.app:app_from_env")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--log-level", default="warning")
    a = ap.parse_args(argv)
    uvicorn.run(
        a.factory,
        factory=True,
        host=a.host,
        port=a.port,
        log_level=a.log_level,
        **config_kwargs(),
    )


if __name__ == "__main__":
    main()
