"""Which file formats we accept: the core decides (``hks.io.sniff_format``)."""

from __future__ import annotations

from hks.errors import InvalidCloudError
from hks.io import sniff_format

from .errors import UnsupportedMediaType


def sniff(head: bytes, filename: str | None) -> str:
    """Format name of an upload from its first bytes (and name), or 415.

    Both a foreign format (ZIP, LAS, STL...) and a name that lies about the bytes
    (``part.ply`` that is not PLY) are a media-type problem, not bad geometry.
    """
    try:
        return sniff_format(head, filename)
    except InvalidCloudError as e:
        raise UnsupportedMediaType(e.detail) from None
