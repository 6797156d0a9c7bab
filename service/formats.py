"""Which file formats we accept: the core decides (``hks.io.sniff_format``)."""

from __future__ import annotations

import re

from hks.errors import InvalidCloudError
from hks.io import sniff_format

from .errors import UnsupportedMediaType

#: the sniffer sees at most this much of the file part (``service.upload`` holds to it)
SNIFF_BYTES = 16 * 1024

# what a file name typed where the file should be looks like: one word with a dot or slash
_LOOKS_LIKE_PATH = re.compile(r"^[^\s\"'<>|]{1,255}$")


def sniff(head: bytes, filename: str | None) -> str:
    """Format name of an upload from its first bytes (and name), or 415.

    Both a foreign format (ZIP, LAS, STL...) and a name that lies about the bytes
    (``part.ply`` that is not PLY) are a media-type problem, not bad geometry.
    Text that is no table of points (prose, two columns, or a file *name*: the
    commonest curl slip, ``-F file=cube.ply`` without ``@``) is told as such,
    with the bytes received and, for a name, the command that was meant.
    """
    try:
        return sniff_format(head, filename)
    except InvalidCloudError as e:
        if e.data.get("detected") == "text":
            raise UnsupportedMediaType(
                _not_a_cloud(head, filename, str(e.data["reason"]))
            ) from None
        raise UnsupportedMediaType(e.detail) from None


def _not_a_cloud(head: bytes, filename: str | None, reason: str) -> str:
    whole = len(head) < SNIFF_BYTES  # the head is then the whole part
    held = f"holds {len(head)} bytes of text" if whole else "starts with text"
    text = head.decode("utf-8", errors="replace").strip()
    if filename is None and whole and _LOOKS_LIKE_PATH.match(text) and ("." in text or "/" in text):
        # a form field, not a file: curl -F file=cube.ply sends the name itself
        return f"the file part {held}, not a point cloud: did you mean -F file=@{text}?"
    shown = text[:40] + ("..." if len(text) > 40 else "")
    how = " (sent as a form field, not a file: curl -F file=@PATH)" if filename is None else ""
    return f"the file part {held}, not a point cloud: {reason}; it starts with {shown!r}{how}"
