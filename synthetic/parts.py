"""Seeded samplings of engineering parts with sharp or filleted edges.

The seed paper's Figure 1 is "a part consisting of a union between a smaller and
a larger cube without and with edge blends".  :func:`union_of_cubes` samples
that part, :func:`rounded_box` a single box; both take a fillet radius ``r``
(``0`` = sharp edges) and draw points uniformly by area from
``numpy.random.default_rng(seed)``, optionally with isotropic Gaussian noise.

Fillets are exact, not approximated:

* a **rounded box** is the Minkowski sum of the box shrunk by ``r`` with a ball
  of radius ``r``: flat faces, quarter cylinders along the 12 edges and sphere
  octants at the 8 corners;
* the **filleted union** rounds every convex edge of both cubes the same way
  and blends the *concave* edges where the small cube stands on the big one
  with a rolling-ball fillet of the same radius: quarter cylinders (concave)
  along the four sides and quarter tori (tube radius ``r``, centre-line radius
  ``2 r``) around the four rounded vertical edges of the small cube.  So the
  filleted union has no sharp edge left, and its smallest feature radius is
  exactly ``r`` (this is not the union of two rounded boxes, which would keep
  a sharp concave edge at the junction).

The surface is a list of analytic patches (rectangles with an optional
rounded-square hole, cylinder sectors, sphere octants, torus sectors); the
number of points on each is drawn from a multinomial with probabilities
proportional to the exact patch areas, and each patch is sampled uniformly
(rejection on the hole and on the torus' area element), so the result is
uniform by area on the whole surface.

Besides the points, a :class:`PartSample` carries the noiseless surface
points, their exact outward normals, the kind of patch each point was drawn
from (face, edge blend, corner blend), the exact area, and the edges and
vertices of the *sharp* part, to classify points by their distance to the
features (:meth:`PartSample.edge_distance`).

:func:`rounded_box_mesh` and :func:`union_of_cubes_mesh` build fine triangle
meshes of the same surfaces, for cotangent-Laplacian references.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hks.errors import HKSError

FACE, EDGE, CORNER = 0, 1, 2
"""Values of :attr:`PartSample.kind`: flat face, edge blend (or sharp-edge strip
``r = 0``: none), vertex blend."""


@dataclass(frozen=True)
class PartSample:
    """A seeded sampling of a part.

    Attributes
    ----------
    points : ndarray of shape (n, 3)
        The sample, noise included.
    surface : ndarray of shape (n, 3)
        The same points before noise (exactly on the surface).
    normals : ndarray of shape (n, 3)
        Exact outward unit normals at ``surface``.
    kind : ndarray of shape (n,)
        ``FACE`` (0), ``EDGE`` (1, a cylindrical fillet, convex or concave) or
        ``CORNER`` (2, a sphere octant or a torus sector).  All ``FACE`` when
        ``fillet_radius == 0``.
    concave : ndarray of shape (n,)
        True on concave fillets (where the small cube meets the big one).
    area : float
        Exact surface area.
    fillet_radius : float
        ``r``; 0 for sharp edges.  It is the part's smallest feature radius
        (its reach) when positive.
    edges : ndarray of shape (m, 2, 3)
        End points of the edges of the *sharp* part (the fillets run along them).
    edge_convex : ndarray of shape (m,)
    corners : ndarray of shape (c, 3)
        Vertices of the sharp part.
    corner_convex : ndarray of shape (c,)
        True at convex vertices (all three dihedral angles convex).
    """

    points: np.ndarray
    surface: np.ndarray
    normals: np.ndarray
    kind: np.ndarray
    concave: np.ndarray
    area: float
    fillet_radius: float
    edges: np.ndarray
    edge_convex: np.ndarray
    corners: np.ndarray
    corner_convex: np.ndarray

    def edge_distance(self, points: np.ndarray | None = None) -> np.ndarray:
        """Distance of each point to the nearest edge of the sharp part.

        Parameters
        ----------
        points : ndarray of shape (p, 3), optional
            Defaults to :attr:`surface`.

        Returns
        -------
        distance : ndarray of shape (p,)
        """
        pts = self.surface if points is None else np.asarray(points, dtype=np.float64)
        return _segment_distance(pts, self.edges).min(axis=1)

    def nearest_edge(self, points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Distance to, and index into :attr:`edges` of, each point's nearest edge.

        Returns
        -------
        distance : ndarray of shape (p,)
        index : ndarray of shape (p,)
        """
        pts = self.surface if points is None else np.asarray(points, dtype=np.float64)
        d = _segment_distance(pts, self.edges)
        i = np.argmin(d, axis=1)
        return d[np.arange(pts.shape[0]), i], i

    def corner_distance(self, points: np.ndarray | None = None) -> np.ndarray:
        """Distance of each point to the nearest vertex of the sharp part, shape (p,)."""
        pts = self.surface if points is None else np.asarray(points, dtype=np.float64)
        d = np.linalg.norm(pts[:, None, :] - self.corners[None, :, :], axis=2)
        return d.min(axis=1)

    def nearest_corner(self, points: np.ndarray | None = None) -> np.ndarray:
        """Index into :attr:`corners` of each point's nearest vertex, shape (p,)."""
        pts = self.surface if points is None else np.asarray(points, dtype=np.float64)
        d = np.linalg.norm(pts[:, None, :] - self.corners[None, :, :], axis=2)
        return np.argmin(d, axis=1)


# --- patches ----------------------------------------------------------------------


@dataclass(frozen=True)
class _Rect:
    """``o + u a + v b`` for u in [-su, su], v in [-sv, sv], minus an optional hole.

    The hole is the set of (u, v) within ``hole_d`` of the rectangle
    ``|u| <= hole_su, |v| <= hole_sv`` (a rounded rectangle; ``hole_d = 0`` is a
    sharp one).  ``hole_su < 0`` means no hole.
    """

    o: np.ndarray
    a: np.ndarray
    b: np.ndarray
    su: float
    sv: float
    normal: np.ndarray
    hole_su: float = -1.0
    hole_sv: float = -1.0
    hole_d: float = 0.0

    @property
    def area(self) -> float:
        full = 4.0 * self.su * self.sv
        if self.hole_su < 0:
            return full
        s1, s2, d = self.hole_su, self.hole_sv, self.hole_d
        return full - (4 * s1 * s2 + 4 * d * (s1 + s2) + math.pi * d * d)

    def sample(self, rng: np.random.Generator, m: int) -> tuple[np.ndarray, np.ndarray]:
        uv = np.empty((0, 2))
        keep_frac = self.area / (4.0 * self.su * self.sv)
        while uv.shape[0] < m:
            want = int((m - uv.shape[0]) / keep_frac * 1.1) + 16
            cand = (rng.random((want, 2)) * 2 - 1) * np.array([self.su, self.sv])
            if self.hole_su >= 0:
                qu = np.maximum(np.abs(cand[:, 0]) - self.hole_su, 0.0)
                qv = np.maximum(np.abs(cand[:, 1]) - self.hole_sv, 0.0)
                inside = np.hypot(qu, qv) <= self.hole_d
                if self.hole_d == 0:
                    inside = (np.abs(cand[:, 0]) <= self.hole_su) & (
                        np.abs(cand[:, 1]) <= self.hole_sv
                    )
                cand = cand[~inside]
            uv = np.concatenate([uv, cand])
        uv = uv[:m]
        pts = self.o + uv[:, :1] * self.a + uv[:, 1:] * self.b
        return pts, np.broadcast_to(self.normal, pts.shape).copy()


@dataclass(frozen=True)
class _Cyl:
    """``c + s w + r (cos th ea + sin th eb)``, s in [0, length], th in [th0, th1].

    ``sign = +1``: the solid is inside the cylinder (convex fillet); ``-1``: outside
    (concave fillet), so the outward normal points to the axis.
    """

    c: np.ndarray
    w: np.ndarray
    length: float
    r: float
    ea: np.ndarray
    eb: np.ndarray
    th0: float
    th1: float
    sign: float

    @property
    def area(self) -> float:
        return self.r * (self.th1 - self.th0) * self.length

    def sample(self, rng: np.random.Generator, m: int) -> tuple[np.ndarray, np.ndarray]:
        s = rng.random(m)[:, None] * self.length
        th = (self.th0 + rng.random(m) * (self.th1 - self.th0))[:, None]
        radial = np.cos(th) * self.ea + np.sin(th) * self.eb
        return self.c + s * self.w + self.r * radial, self.sign * radial


@dataclass(frozen=True)
class _Octant:
    """The part of the sphere (c, r) where each coordinate has the sign of ``signs``."""

    c: np.ndarray
    r: float
    signs: np.ndarray

    @property
    def area(self) -> float:
        return 0.5 * math.pi * self.r * self.r

    def sample(self, rng: np.random.Generator, m: int) -> tuple[np.ndarray, np.ndarray]:
        g = np.abs(rng.standard_normal((m, 3))) * self.signs
        nrm = g / np.linalg.norm(g, axis=1, keepdims=True)
        return self.c + self.r * nrm, nrm


@dataclass(frozen=True)
class _ConcaveTorus:
    """Rolling-ball blend around a rounded vertical edge standing on a plane.

    Points ``axis + (R - r cos phi)(cos psi, sin psi, 0) + (0, 0, zc - r sin phi)``
    for psi in [psi0, psi0 + pi/2], phi in [0, pi/2]; the ball's centre runs on the
    circle of radius ``R`` at height ``zc``, and the outward normal of the solid
    points to it.
    """

    axis: np.ndarray  # (x, y) of the vertical axis, z ignored
    zc: float
    big_r: float
    r: float
    psi0: float

    @property
    def area(self) -> float:
        # integral of (R - r cos phi) r dphi dpsi over a quarter turn
        return 0.5 * math.pi * self.r * (self.big_r * 0.5 * math.pi - self.r)

    def sample(self, rng: np.random.Generator, m: int) -> tuple[np.ndarray, np.ndarray]:
        phis = np.empty(0)
        while phis.size < m:
            cand = rng.random(2 * (m - phis.size) + 16) * 0.5 * math.pi
            # area element is proportional to R - r cos(phi) in [R - r, R]
            keep = rng.random(cand.size) * self.big_r <= self.big_r - self.r * np.cos(cand)
            phis = np.concatenate([phis, cand[keep]])
        phi = phis[:m][:, None]
        psi = (self.psi0 + rng.random(m) * 0.5 * math.pi)[:, None]
        horiz = np.concatenate([np.cos(psi), np.sin(psi), np.zeros_like(psi)], axis=1)
        ez = np.array([0.0, 0.0, 1.0])
        base = np.array([self.axis[0], self.axis[1], self.zc])
        pts = base + (self.big_r - self.r * np.cos(phi)) * horiz - self.r * np.sin(phi) * ez
        nrm = np.cos(phi) * horiz + np.sin(phi) * ez
        return pts, nrm


_Patch = _Rect | _Cyl | _Octant | _ConcaveTorus


def _unit(i: int) -> np.ndarray:
    e = np.zeros(3)
    e[i] = 1.0
    return e


def _rounded_box_patches(
    centre: np.ndarray,
    half: np.ndarray,
    r: float,
    *,
    skip_bottom: bool = False,
    top_hole: tuple[float, float, float] | None = None,
) -> list[tuple[_Patch, int, bool]]:
    """Patches of the box (centre, half-extents) rounded with radius r.

    ``skip_bottom`` drops the -z face and the blends of its edges and corners (the
    small cube stands there); ``top_hole = (su, sv, d)`` cuts a rounded-square hole
    out of the +z face.  Returns (patch, kind, concave) triples.
    """
    inner = half - r
    out: list[tuple[_Patch, int, bool]] = []
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        for s in (-1.0, 1.0):
            if skip_bottom and i == 2 and s < 0:
                continue
            o = centre + s * half[i] * _unit(i)
            hole = (-1.0, -1.0, 0.0)
            if top_hole is not None and i == 2 and s > 0:
                hole = top_hole
            # for i = 2, (j, k) = (0, 1): u along x, v along y as the hole expects
            out.append(
                (
                    _Rect(o, _unit(j), _unit(k), inner[j], inner[k], s * _unit(i), *hole),
                    FACE,
                    False,
                )
            )
    if r <= 0:
        return out
    for i in range(3):  # edges parallel to axis i
        j, k = (i + 1) % 3, (i + 2) % 3
        for sj in (-1.0, 1.0):
            for sk in (-1.0, 1.0):
                if skip_bottom and ((j == 2 and sj < 0) or (k == 2 and sk < 0)):
                    continue
                c = centre + sj * inner[j] * _unit(j) + sk * inner[k] * _unit(k)
                c = c - inner[i] * _unit(i)
                cyl = _Cyl(
                    c,
                    _unit(i),
                    2 * inner[i],
                    r,
                    sj * _unit(j),
                    sk * _unit(k),
                    0.0,
                    0.5 * math.pi,
                    1.0,
                )
                out.append((cyl, EDGE, False))
    for sx in (-1.0, 1.0):
        for sy in (-1.0, 1.0):
            for sz in (-1.0, 1.0):
                if skip_bottom and sz < 0:
                    continue
                signs = np.array([sx, sy, sz])
                out.append((_Octant(centre + signs * inner, r, signs), CORNER, False))
    return out


def _box_edges(centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    segs = []
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        for sj in (-1.0, 1.0):
            for sk in (-1.0, 1.0):
                mid = centre + sj * half[j] * _unit(j) + sk * half[k] * _unit(k)
                segs.append([mid - half[i] * _unit(i), mid + half[i] * _unit(i)])
    return np.array(segs)


def _box_corners(centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return centre + signs * half


def _sample_patches(
    patches: list[tuple[_Patch, int, bool]], n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    areas = np.array([p.area for p, _, _ in patches])
    keep = areas > 0
    patches = [p for p, k in zip(patches, keep, strict=True) if k]
    areas = areas[keep]
    total = float(areas.sum())
    counts = rng.multinomial(n, areas / total)
    pts, nrm, kind, conc = [], [], [], []
    for (patch, kd, cc), m in zip(patches, counts, strict=True):
        if m == 0:
            continue
        p, q = patch.sample(rng, int(m))
        pts.append(p)
        nrm.append(q)
        kind.append(np.full(m, kd, dtype=np.int8))
        conc.append(np.full(m, cc))
    # shuffle so that the order of the points says nothing about the patches
    perm = rng.permutation(n)
    return (
        np.concatenate(pts)[perm],
        np.concatenate(nrm)[perm],
        np.concatenate(kind)[perm],
        np.concatenate(conc)[perm],
        total,
    )


def _finish(
    rng: np.random.Generator,
    sampled: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float],
    noise: float,
    r: float,
    edges: np.ndarray,
    edge_convex: np.ndarray,
    corners: np.ndarray,
    corner_convex: np.ndarray,
) -> PartSample:
    surf, nrm, kind, conc, area = sampled
    pts = surf + rng.normal(scale=noise, size=surf.shape) if noise > 0 else surf.copy()
    return PartSample(
        points=pts,
        surface=surf,
        normals=nrm,
        kind=kind,
        concave=conc,
        area=area,
        fillet_radius=float(r),
        edges=edges,
        edge_convex=edge_convex,
        corners=corners,
        corner_convex=corner_convex,
    )


def _check_common(n: int, r: float, noise: float) -> None:
    if n < 1:
        raise HKSError("n must be positive", n=n)
    if not r >= 0:
        raise HKSError("fillet_radius must be >= 0", fillet_radius=r)
    if not noise >= 0:
        raise HKSError("noise must be >= 0", noise=noise)


# --- public samplers ----------------------------------------------------------------


def rounded_box(
    n: int,
    *,
    size: tuple[float, float, float] = (2.0, 2.0, 2.0),
    fillet_radius: float = 0.25,
    noise: float = 0.0,
    seed: int = 0,
) -> PartSample:
    """Uniform points on an axis-aligned box centred at 0 with filleted edges.

    Parameters
    ----------
    n : int
    size : (float, float, float)
        Edge lengths of the (unrounded) box.
    fillet_radius : float
        Radius ``r`` of every edge and corner blend, ``0 <= r <= min(size) / 2``;
        0 gives the sharp box.
    noise : float
        Standard deviation of the isotropic Gaussian noise added to the points.
    seed : int

    Returns
    -------
    PartSample
        Area ``2(a'b' + b'c' + c'a') + 2 pi r (a' + b' + c') + 4 pi r^2`` with
        ``a' = a - 2r`` etc.
    """
    r = float(fillet_radius)
    _check_common(n, r, noise)
    half = np.asarray(size, dtype=np.float64) / 2
    if half.shape != (3,) or np.any(half <= 0):
        raise HKSError("size must be three positive lengths", size=size)
    if r > half.min() + 1e-12:
        raise HKSError("fillet_radius must be at most half the smallest edge", fillet_radius=r)
    rng = np.random.default_rng(seed)
    centre = np.zeros(3)
    sampled = _sample_patches(_rounded_box_patches(centre, half, r), n, rng)
    edges = _box_edges(centre, half)
    return _finish(
        rng,
        sampled,
        noise,
        r,
        edges,
        np.ones(len(edges), dtype=bool),
        _box_corners(centre, half),
        np.ones(8, dtype=bool),
    )


def union_of_cubes_layout(big_edge: float, small_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres of the big and the small cube: big at 0, small centred on its top face.

    Returns
    -------
    big_centre, small_centre : ndarray of shape (3,)
    """
    return np.zeros(3), np.array([0.0, 0.0, 0.5 * big_edge + 0.5 * small_edge])


def max_union_fillet(big_edge: float = 2.0, small_edge: float = 1.0) -> float:
    """Largest fillet radius of :func:`union_of_cubes`: ``min(s / 2, (B - s) / 4)``.

    The concave blend around the small cube reaches ``2 r`` beyond its rounded
    footprint; it must end before the big cube's top-edge fillet begins.
    """
    return min(0.5 * small_edge, 0.25 * (big_edge - small_edge))


def union_of_cubes(
    n: int,
    *,
    big_edge: float = 2.0,
    small_edge: float = 1.0,
    fillet_radius: float = 0.0,
    noise: float = 0.0,
    seed: int = 0,
) -> PartSample:
    """Uniform points on a small cube standing centred on a big one (seed Figure 1).

    The big cube is ``[-B/2, B/2]^3``; the small one has its bottom face on the
    big one's top face, centred.  With ``fillet_radius = r > 0`` every convex edge
    and vertex is rounded (Minkowski rounding with a ball of radius r) and the
    four concave edges at the junction get rolling-ball fillets of the same
    radius, so the surface is C1 everywhere and its reach is r.

    Parameters
    ----------
    n : int
    big_edge, small_edge : float
        Edge lengths B > s of the two cubes.
    fillet_radius : float
        ``0 <= r <= max_union_fillet(B, s)``.
    noise : float
        Standard deviation of the isotropic Gaussian noise.
    seed : int

    Returns
    -------
    PartSample
        Sharp area ``6 B^2 + 4 s^2``.
    """
    r = float(fillet_radius)
    _check_common(n, r, noise)
    big, small = float(big_edge), float(small_edge)
    if not 0 < small < big:
        raise HKSError("need 0 < small_edge < big_edge", big_edge=big, small_edge=small)
    if r > max_union_fillet(big, small) + 1e-12:
        raise HKSError(
            f"fillet_radius must be at most {max_union_fillet(big, small):.4g} (min(s/2, (B-s)/4))",
            fillet_radius=r,
        )
    H, h = 0.5 * big, 0.5 * small
    c_big, c_small = union_of_cubes_layout(big, small)
    half_big, half_small = np.full(3, H), np.full(3, h)
    # the big top face loses the small cube's footprint and its concave blend:
    # the square |x|,|y| <= h - r grown by 2 r (the blend ends 2 r from it)
    patches = _rounded_box_patches(c_big, half_big, r, top_hole=(h - r, h - r, 2 * r))
    patches += _rounded_box_patches(c_small, half_small, r, skip_bottom=True)
    if r > 0:
        ez = _unit(2)
        zc = H + r  # height of the rolling ball's centre
        for i in range(2):  # concave quarter cylinders along the four sides
            j = 1 - i
            for s in (-1.0, 1.0):
                c = (h + r) * s * _unit(i) - (h - r) * _unit(j) + zc * ez
                # theta = pi .. 3pi/2 in the (s e_i, e_z) plane: from the wall down to
                # the top face
                cyl = _Cyl(
                    c, _unit(j), 2 * (h - r), r, s * _unit(i), ez, math.pi, 1.5 * math.pi, -1.0
                )
                patches.append((cyl, EDGE, True))
        for sx, sy, psi0 in ((1, 1, 0.0), (-1, 1, 0.5), (-1, -1, 1.0), (1, -1, 1.5)):
            axis = np.array([sx * (h - r), sy * (h - r)])
            patches.append((_ConcaveTorus(axis, zc, 2 * r, r, psi0 * math.pi), CORNER, True))
    rng = np.random.default_rng(seed)
    sampled = _sample_patches(patches, n, rng)
    e_big, e_small = _box_edges(c_big, half_big), _box_edges(c_small, half_small)
    # the small cube's bottom edges are the concave junction edges
    small_bottom = np.all(np.isclose(e_small[:, :, 2], H), axis=1)
    edges = np.concatenate([e_big, e_small])
    convex = np.concatenate([np.ones(len(e_big), dtype=bool), ~small_bottom])
    k_big, k_small = _box_corners(c_big, half_big), _box_corners(c_small, half_small)
    corners = np.concatenate([k_big, k_small])
    corner_convex = np.concatenate([np.ones(8, dtype=bool), k_small[:, 2] > H])
    return _finish(rng, sampled, noise, r, edges, convex, corners, corner_convex)


def union_of_cubes_area(
    big_edge: float = 2.0, small_edge: float = 1.0, fillet_radius: float = 0.0
) -> float:
    """Exact area of :func:`union_of_cubes`'s surface (closed form)."""
    B, s, r = float(big_edge), float(small_edge), float(fillet_radius)
    si = s - 2 * r
    big = rounded_box_area((B, B, B), r)
    small = rounded_box_area((s, s, s), r)
    # small: drop its bottom face, 4 bottom edges (quarter cylinders), 4 bottom octants
    small -= si * si + 4 * (0.5 * math.pi * r * si) + 4 * (0.5 * math.pi * r * r)
    # big top face: drop the rounded square |x|,|y| <= s/2 - r grown by 2 r
    big -= si * si + 4 * si * 2 * r + math.pi * (2 * r) ** 2
    concave = 4 * (0.5 * math.pi * r * si) + 4 * (0.5 * math.pi * r * r * (math.pi - 1))
    return big + small + concave


def rounded_box_area(size: tuple[float, float, float], fillet_radius: float) -> float:
    """Exact area of :func:`rounded_box`'s surface (closed form)."""
    a, b, c = (float(x) - 2 * fillet_radius for x in size)
    r = float(fillet_radius)
    return 2 * (a * b + b * c + c * a) + 2 * math.pi * r * (a + b + c) + 4 * math.pi * r * r


# --- reference meshes ----------------------------------------------------------------


def _axis_nodes(half: float, r: float, h: float) -> np.ndarray:
    """Grid nodes on [-half, half]: uniform on the inner part, tan-spaced on the bands.

    The band of width r next to each end maps onto 45 degrees of the fillet arc
    (see :func:`rounded_box_mesh`); nodes at ``r tan(alpha)`` with alpha uniform
    make the mapped arc uniform too.
    """
    inner = half - r
    if inner <= 1e-12:  # r = half: no flat part, the nodes meet at the middle
        mid = np.zeros(1)
    else:
        mid = np.linspace(-inner, inner, max(2, math.ceil(2 * inner / h)) + 1)
    if r <= 0:
        return mid
    n_band = max(1, math.ceil(0.25 * math.pi * r / h))
    band = inner + r * np.tan(np.linspace(0, 0.25 * math.pi, n_band + 1)[1:])
    return np.concatenate([-band[::-1], mid, band])


def _box_surface_grid(
    xs: np.ndarray, ys: np.ndarray, zs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Triangulated surface of the box spanned by the node arrays (shared vertices)."""
    nodes = (xs, ys, zs)
    dims = np.array([len(xs), len(ys), len(zs)])
    keys: list[np.ndarray] = []
    tris: list[np.ndarray] = []
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        for end in (0, dims[i] - 1):
            gj, gk = np.meshgrid(np.arange(dims[j]), np.arange(dims[k]), indexing="ij")
            key = np.empty((gj.size, 3), dtype=np.int64)
            key[:, i] = end
            key[:, j] = gj.ravel()
            key[:, k] = gk.ravel()
            base = sum(len(x) for x in keys)
            idx = base + np.arange(gj.size).reshape(gj.shape)
            a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
            c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
            tris.append(np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]))
            keys.append(key)
    allkeys = np.concatenate(keys)
    uniq, inv = np.unique(allkeys, axis=0, return_inverse=True)
    faces = inv.ravel()[np.concatenate(tris)]
    verts = np.stack([nodes[a][uniq[:, a]] for a in range(3)], axis=1)
    return verts, faces


def rounded_box_mesh(
    *,
    size: tuple[float, float, float] = (2.0, 2.0, 2.0),
    fillet_radius: float = 0.25,
    edge_length: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """A fine triangle mesh of :func:`rounded_box`'s surface, vertices exactly on it.

    With ``r`` equal to half the (cubic) size it is the equiangular cubed sphere.

    The box is gridded (uniform inner part, ``tan``-spaced bands of width r at
    the ends of each axis) and every vertex ``p`` mapped to
    ``q + r (p - q) / |p - q|`` with ``q`` the nearest point of the box shrunk by
    r: the bands become the quarter-cylinders and the corner squares the sphere
    octants, with uniformly spaced arcs.

    Returns
    -------
    vertices : ndarray of shape (v, 3)
    faces : ndarray of shape (f, 3)
    """
    r = float(fillet_radius)
    half = np.asarray(size, dtype=np.float64) / 2
    xs, ys, zs = (_axis_nodes(half[a], r, edge_length) for a in range(3))
    verts, faces = _box_surface_grid(xs, ys, zs)
    if r > 0:
        inner = half - r
        q = np.clip(verts, -inner, inner)
        d = verts - q
        nd = np.linalg.norm(d, axis=1, keepdims=True)
        verts = np.where(nd > 0, q + r * d / np.where(nd > 0, nd, 1.0), verts)
    return verts, faces


def union_of_cubes_mesh(
    *, big_edge: float = 2.0, small_edge: float = 1.0, edge_length: float = 0.03125
) -> tuple[np.ndarray, np.ndarray]:
    """A fine triangle mesh of the *sharp* :func:`union_of_cubes` surface.

    Built as the boundary of a voxelisation on a grid of step ``h`` that fits
    both cubes exactly (``h`` is shrunk so that ``small_edge / 2`` is a whole
    number of steps), so the mesh *is* the polycube surface, not an
    approximation.

    Returns
    -------
    vertices : ndarray of shape (v, 3)
    faces : ndarray of shape (f, 3)
    """
    B, s = float(big_edge), float(small_edge)
    m_half = max(1, math.ceil(0.5 * s / edge_length))
    h = 0.5 * s / m_half
    nb, ns = round(B / h), 2 * m_half
    if not math.isclose(nb * h, B, rel_tol=1e-9) or (nb - ns) % 2:
        raise HKSError("big_edge must be small_edge times a whole number of grid steps")
    # voxel occupancy: x, y in [-B/2, B/2], z in [-B/2, B/2 + s]
    occ = np.zeros((nb + 2, nb + 2, nb + ns + 2), dtype=bool)  # one empty layer around
    occ[1 : nb + 1, 1 : nb + 1, 1 : nb + 1] = True
    lo = 1 + (nb - ns) // 2
    occ[lo : lo + ns, lo : lo + ns, nb + 1 : nb + ns + 1] = True
    quads: list[np.ndarray] = []
    for axis in range(3):
        diff = np.diff(occ.astype(np.int8), axis=axis)
        face_idx = np.argwhere(diff != 0)  # face between voxel c and c + e_axis
        o = face_idx.copy()
        o[:, axis] += 1  # the shared face lies at grid coordinate c_axis + 1
        j, k = (axis + 1) % 3, (axis + 2) % 3
        ej = np.zeros(3, dtype=np.int64)
        ek = np.zeros(3, dtype=np.int64)
        ej[j], ek[k] = 1, 1
        quads.append(np.stack([o, o + ej, o + ej + ek, o + ek], axis=1))
    q = np.concatenate(quads)  # (f, 4, 3) integer corners
    uniq, inv = np.unique(q.reshape(-1, 3), axis=0, return_inverse=True)
    inv = inv.ravel().reshape(-1, 4)
    faces = np.concatenate([inv[:, [0, 1, 2]], inv[:, [0, 2, 3]]])
    verts = (uniq - 1).astype(np.float64) * h
    verts[:, :2] -= 0.5 * B
    verts[:, 2] -= 0.5 * B
    return verts, faces


def _segment_distance(pts: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """Distances of (p, 3) points to (m, 2, 3) segments, shape (p, m)."""
    a = segs[:, 0, :]
    d = segs[:, 1, :] - a
    dd = np.einsum("mi,mi->m", d, d)
    rel = pts[:, None, :] - a[None, :, :]
    s = np.clip(np.einsum("pmi,mi->pm", rel, d) / dd, 0.0, 1.0)
    return np.linalg.norm(rel - s[:, :, None] * d[None, :, :], axis=2)
