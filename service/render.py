"""Pictures of clouds without a GPU or a plotting library: a numpy point splatter
and a PNG encoder (zlib).

``render(points, values, ...)`` projects the points orthographically from a view
given by azimuth (about +z) and elevation, colours them by ``values`` through a
viridis-like colour map (1st..99th percentile), shades them, resolves
overlaps with a z-buffer (nearest point wins each pixel), and marks
``markers`` (e.g. HKS maxima) with rings drawn on top.  A 100k-point cloud
renders in well under a second.

Shading: with ``normals`` (the cloud's estimated normals), Lambert with one
key light from the upper left (and a weak fill from the right) plus an ambient
term, each normal
turned towards the camera (so the sign of an unoriented normal does not
matter), which makes faces, edges and fillets legible; without, nearer is
brighter.  ``colorbar`` (``service.colorbar.ColorBar``) is drawn at the right,
the cloud fitted into the rest.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from .colorbar import ColorBar

#: viridis at 9 stops (matplotlib's, rounded): cheap and perceptually ordered
_VIRIDIS = np.array(
    [
        [68, 1, 84],
        [71, 44, 122],
        [59, 81, 139],
        [44, 113, 142],
        [33, 144, 141],
        [39, 173, 129],
        [92, 200, 99],
        [170, 220, 50],
        [253, 231, 37],
    ],
    dtype=np.float64,
)
#: segment colours (tab10), for label images
_TAB10 = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
    ],
    dtype=np.float64,
)
#: a diverging map (after Moreland's cool-warm): blue below 0, light grey at 0, red above
_COOLWARM = np.array(
    [
        [59, 76, 192],
        [98, 130, 234],
        [141, 176, 254],
        [184, 208, 249],
        [221, 221, 221],
        [245, 196, 173],
        [244, 154, 123],
        [222, 96, 77],
        [180, 4, 38],
    ],
    dtype=np.float64,
)
MAX_SIDE = 2048
#: the work of one render: points drawn x point_size^2 pixels written.  Over it,
#: a deterministic subset (every k-th point) is drawn: at that density the
#: splats overlap anyway, and the cost of a request stays bounded whatever the
#: cloud's size and the asked point size (2M points at 16 px would be 512M splats)
MAX_SPLATS = 8_000_000
#: splats resolved at once; bounds the temporaries of the z-buffer to ~15 MB
CHUNK_SPLATS = 1 << 18
#: towards the lights in view coordinates (right, up, towards the viewer): a key light
#: from the upper left and a weak fill from the right, so no visible face is flat black
LIGHTS = (
    (np.array([-0.45, 0.7, 0.55]) / np.linalg.norm([-0.45, 0.7, 0.55]), 0.62),
    (np.array([0.7, -0.1, 0.7]) / np.linalg.norm([0.7, -0.1, 0.7]), 0.14),
)
AMBIENT = 0.33


def _ramp(stops: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Piecewise-linear colour map: (n,) u in 0..1 -> (n, 3) float RGB."""
    x = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0) * (len(stops) - 1)
    i = np.minimum(x.astype(np.int64), len(stops) - 2)
    f = (x - i)[:, None]
    return stops[i] * (1 - f) + stops[i + 1] * f


def viridis(u: np.ndarray) -> np.ndarray:
    """(n,) values in 0..1 -> (n, 3) RGB 0..255 (the HKS colour map)."""
    return _ramp(_VIRIDIS, u)


def coolwarm(u: np.ndarray) -> np.ndarray:
    """(n,) values in 0..1 (0.5 = zero) -> (n, 3) RGB 0..255 (deviations)."""
    return _ramp(_COOLWARM, u)


def deviation_colors(deviation: np.ndarray, limit: float) -> np.ndarray:
    """Signed deviations -> (n, 3) RGB, symmetric around 0, clipped at ``+-limit``."""
    d = np.asarray(deviation, dtype=np.float64)
    return coolwarm(0.5 + 0.5 * np.clip(np.nan_to_num(d) / limit, -1.0, 1.0))


def text_scale(width: int, height: int) -> int:
    """Pixel size of the colour bar's font: 1 below ~400 px, 2 at 640 x 480, ..."""
    return int(np.clip(round(min(width, height) / 260), 1, 4))


def colormap(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(n,) values -> (n, 3) float RGB 0..255 (viridis; NaN grey)."""
    v = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(v)
    if lo is None or hi is None:
        if finite.any():
            plo, phi = np.percentile(v[finite], [1, 99])
        else:
            plo, phi = 0.0, 1.0
        lo = float(plo) if lo is None else lo
        hi = float(phi) if hi is None else hi
    span = hi - lo if hi > lo else 1.0
    rgb = viridis((np.where(finite, v, lo) - lo) / span)
    rgb[~finite] = 128.0
    return rgb


def label_colors(labels: np.ndarray) -> np.ndarray:
    """(n,) integer labels -> (n, 3) RGB (negative labels grey)."""
    lab = np.asarray(labels, dtype=np.int64)
    rgb = _TAB10[np.mod(lab, len(_TAB10))].copy()
    rgb[lab < 0] = 160.0
    return rgb


def view_matrix(azimuth: float, elevation: float) -> np.ndarray:
    """Rows: screen right, screen up, towards the viewer (degrees; z is up)."""
    a, e = np.radians(azimuth), np.radians(elevation)
    right = np.array([np.cos(a), np.sin(a), 0.0])
    toward = np.array([np.sin(a) * np.cos(e), -np.cos(a) * np.cos(e), np.sin(e)])
    up = np.cross(toward, right)
    return np.stack([right, up, toward])


def render(
    points: np.ndarray,
    values: np.ndarray | None = None,
    *,
    colors: np.ndarray | None = None,
    markers: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    colorbar: ColorBar | None = None,
    azimuth: float = 35.0,
    elevation: float = 25.0,
    width: int = 640,
    height: int = 480,
    point_size: int | None = None,
    background: tuple[int, int, int] = (255, 255, 255),
    max_splats: int = MAX_SPLATS,
) -> np.ndarray:
    """An (height, width, 3) uint8 image of the cloud; see the module docstring.

    ``colors`` (n, 3) 0..255 overrides ``values``; ``markers`` are point indices;
    ``normals`` (n, 3) shade by Lambert (else by depth); ``colorbar`` is drawn at
    the right.
    """
    pts = np.asarray(points, dtype=np.float64)
    n = pts.shape[0]
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[:] = background
    if n == 0:
        return img
    if colors is None:
        colors = colormap(values if values is not None else np.zeros(n))
    # the cloud is fitted into the picture left of the colour bar
    tscale = text_scale(width, height)
    area_w = plot_width(width, height, colorbar)
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    view = view_matrix(azimuth, elevation)
    q = (pts - centre) @ view.T
    radius = float(np.sqrt((q[:, :2] ** 2).sum(axis=1).max())) or 1.0
    scale = 0.45 * min(area_w, height) / radius
    sx = area_w / 2 + q[:, 0] * scale
    sy = height / 2 - q[:, 1] * scale
    depth = q[:, 2]
    point_size = effective_point_size(n, area_w, height, point_size)
    rgb = np.clip(colors * shading(depth, normals, view)[:, None], 0, 255).astype(np.uint8)

    drawn = splat_subset(n, point_size, max_splats)
    _splat(img, sx, sy, depth, rgb, drawn, point_size)

    if markers is not None and len(markers):
        m = np.asarray(markers, dtype=np.int64)
        r_out = max(5, round(min(width, height) / 80))
        for cx, cy in zip(sx[m], sy[m], strict=True):
            _ring(img, cx, cy, r_out, (0, 0, 0), width=3.0)
            _ring(img, cx, cy, r_out, (255, 40, 40), width=1.6)
    if colorbar is not None:
        colorbar.draw(img, tscale)
    return img


def plot_width(width: int, height: int, colorbar: ColorBar | None) -> int:
    """Pixels of a picture's width the cloud is fitted into: all but the colour bar's."""
    if colorbar is None:
        return width
    return max(width - colorbar.width(text_scale(width, height)), width // 2)


def shading(depth: np.ndarray, normals: np.ndarray | None, view: np.ndarray) -> np.ndarray:
    """Brightness factor of each point: Lambert + ambient with ``normals`` (turned
    towards the camera), with a slight depth cue; else nearer is brighter (0.55..1)."""
    dspan = float(depth.max() - depth.min()) or 1.0
    near = (depth - depth.min()) / dspan
    if normals is None:
        return 0.55 + 0.45 * near
    nv = np.asarray(normals, dtype=np.float64) @ view.T  # in view coordinates
    nv *= np.where(nv[:, 2:3] < 0, -1.0, 1.0)  # facing the camera
    norm = np.linalg.norm(nv, axis=1)
    nv /= np.where(norm > 0, norm, 1.0)[:, None]
    light = AMBIENT + sum(w * np.clip(nv @ d, 0.0, 1.0) for d, w in LIGHTS)
    return np.minimum(light, 1.0) * (0.85 + 0.15 * near)


def effective_point_size(n: int, width: int, height: int, point_size: int | None) -> int:
    """``point_size``, or by default enough that a surface sampled at n points
    closes up at this image size."""
    if point_size is not None:
        return point_size
    return int(np.clip(round(2.2 * min(width, height) / np.sqrt(max(n, 1))), 1, 8))


def splat_subset(n: int, point_size: int, max_splats: int = MAX_SPLATS) -> np.ndarray:
    """Indices of the points a render draws: all, or every k-th so that at most
    ``max_splats`` pixels are written (deterministic: the same cloud gives the
    same picture)."""
    step = max(1, -(-n * point_size * point_size // max(max_splats, 1)))
    return np.arange(0, n, step)


def _splat(
    img: np.ndarray,
    sx: np.ndarray,
    sy: np.ndarray,
    depth: np.ndarray,
    rgb: np.ndarray,
    drawn: np.ndarray,
    point_size: int,
) -> None:
    """Squares of ``point_size`` px with a z-buffer (nearest wins; on equal depth the
    lower index), in chunks of ``CHUNK_SPLATS`` so that no array is n x s^2."""
    height, width = img.shape[:2]
    zbuf = np.full(height * width, -np.inf)
    owner = np.full(height * width, -1, dtype=np.int32 if rgb.shape[0] < 2**31 else np.int64)
    s2 = point_size * point_size
    ox, oy = np.meshgrid(np.arange(point_size), np.arange(point_size))
    off = point_size // 2
    dx, dy = (ox.ravel() - off)[None, :], (oy.ravel() - off)[None, :]
    per_chunk = max(1, CHUNK_SPLATS // s2)
    for c0 in range(0, drawn.shape[0], per_chunk):
        idx = drawn[c0 : c0 + per_chunk]
        px = (np.floor(sx[idx])[:, None] + dx).astype(np.int64).ravel()
        py = (np.floor(sy[idx])[:, None] + dy).astype(np.int64).ravel()
        who = np.repeat(idx, s2)
        ok = (px >= 0) & (px < width) & (py >= 0) & (py < height)
        flat, who = py[ok] * width + px[ok], who[ok]
        # per pixel of this chunk: the nearest sample (lexsort is stable: lower index first)
        order = np.lexsort((-depth[who], flat))
        flat, who = flat[order], who[order]
        first = np.ones(flat.shape[0], dtype=bool)
        first[1:] = flat[1:] != flat[:-1]
        flat, who = flat[first], who[first]
        # against earlier chunks (lower indices): strictly nearer wins
        nearer = depth[who] > zbuf[flat]
        zbuf[flat[nearer]] = depth[who[nearer]]
        owner[flat[nearer]] = who[nearer]
    hit = owner >= 0
    img.reshape(-1, 3)[hit] = rgb[owner[hit]]


def _ring(
    img: np.ndarray, cx: float, cy: float, r: float, color: tuple[int, int, int], width: float
) -> None:
    h, w = img.shape[:2]
    x0, x1 = max(0, int(cx - r - width)), min(w, int(cx + r + width) + 1)
    y0, y1 = max(0, int(cy - r - width)), min(h, int(cy + r + width) + 1)
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1]
    d = np.hypot(xx + 0.5 - cx, yy + 0.5 - cy)
    img[y0:y1, x0:x1][np.abs(d - r) <= width / 2] = color


def encode_png(img: np.ndarray, *, level: int = 6) -> bytes:
    """(h, w, 3) or (h, w, 4) uint8 -> PNG bytes (8-bit RGB/RGBA, filter 0)."""
    a = np.ascontiguousarray(img, dtype=np.uint8)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"expected an (h, w, 3|4) image, got {a.shape}")
    h, w, c = a.shape
    raw = np.zeros((h, 1 + w * c), dtype=np.uint8)  # each row: filter byte 0, then pixels
    raw[:, 1:] = a.reshape(h, w * c)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data))
            + tag
            + data
            + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
        )

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 6 if c == 4 else 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw.tobytes(), level))
        + chunk(b"IEND", b"")
    )


def decode_png(data: bytes) -> np.ndarray:
    """Decode what :func:`encode_png` writes (filter 0, 8-bit RGB/RGBA), for tests."""
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        raise ValueError("not a PNG")
    pos, idat, w = 8, b"", 0
    h = c = 0
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        tag = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + length]
        if tag == b"IHDR":
            w, h, _, ctype = struct.unpack(">IIBB", body[:10])
            c = 4 if ctype == 6 else 3
        elif tag == b"IDAT":
            idat += body
        pos += 12 + length
    raw = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(h, 1 + w * c)
    if raw[:, 0].any():
        raise ValueError("only filter type 0 is decoded")
    return raw[:, 1:].reshape(h, w, c).copy()
