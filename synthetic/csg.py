"""Seeded engineering parts as CSG solids sampled uniformly by area.

Eight families (L-brackets with a hole, flanges with bolt holes, stepped
shafts, hex nuts, slotted plates, pipe elbows, gears, unions of boxes), each a
constructive-solid-geometry tree of a few primitives (box, cylinder, convex
prism, torus sector).  The surface of a tree is sampled without meshing:

* union:        ``(dA minus B) + (dB minus A)``
* difference:   ``(dA minus B) + (dB inside A)``

where every primitive's surface is sampled at one common density, so the
result is uniform by area on the whole surface.  Primitives overlap where they
join (no coincident faces, which would leave internal sheets).

``part(family, seed)`` draws an instance with dimensions jittered by +-8 %;
``sample_part`` places it in a random pose with optional non-uniform density
and noise; :mod:`synthetic.scans` makes partial scans of it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .scans import random_rotation
from .shapes import torus_tube

FAMILIES = (
    "l_bracket",
    "flange",
    "stepped_shaft",
    "hex_nut",
    "slotted_plate",
    "pipe_elbow",
    "gear",
    "box_union",
)


def _rot_to(axis: np.ndarray) -> np.ndarray:
    """A rotation taking +z to ``axis``."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, a)
    c = float(z @ a)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


@dataclass
class Solid:
    """A primitive in its local frame placed by ``x_world = R x_local + t``."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def area(self) -> float:
        raise NotImplementedError

    def _sample_local(self, n: int, rng: np.random.Generator) -> np.ndarray:
        raise NotImplementedError

    def _inside_local(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def surface(self, density: float, rng: np.random.Generator) -> np.ndarray:
        n = int(rng.poisson(self.area() * density))
        return self._sample_local(n, rng) @ self.R.T + self.t

    def inside(self, x: np.ndarray) -> np.ndarray:
        return self._inside_local((x - self.t) @ self.R)


@dataclass
class Box(Solid):
    half: np.ndarray = field(default_factory=lambda: np.ones(3))

    def area(self) -> float:
        a, b, c = 2 * self.half
        return float(2 * (a * b + b * c + c * a))

    def _sample_local(self, n: int, rng: np.random.Generator) -> np.ndarray:
        a, b, c = 2 * self.half
        faces = np.array([b * c, b * c, a * c, a * c, a * b, a * b])
        f = rng.choice(6, size=n, p=faces / faces.sum())
        p = (rng.random((n, 3)) * 2 - 1) * self.half
        ax = f // 2
        p[np.arange(n), ax] = np.where(f % 2 == 0, -1.0, 1.0) * self.half[ax]
        return p

    def _inside_local(self, x: np.ndarray) -> np.ndarray:
        return np.all(np.abs(x) < self.half, axis=1)


@dataclass
class Cylinder(Solid):
    """Closed cylinder along local z, from ``z0`` to ``z1``."""

    radius: float = 1.0
    z0: float = -1.0
    z1: float = 1.0

    def area(self) -> float:
        return 2 * math.pi * self.radius * (self.z1 - self.z0) + 2 * math.pi * self.radius**2

    def _sample_local(self, n: int, rng: np.random.Generator) -> np.ndarray:
        r, h = self.radius, self.z1 - self.z0
        side, cap = 2 * math.pi * r * h, math.pi * r * r
        w = rng.choice(3, size=n, p=np.array([side, cap, cap]) / (side + 2 * cap))
        th = rng.random(n) * 2 * math.pi
        rr = np.where(w == 0, r, r * np.sqrt(rng.random(n)))
        z = np.where(w == 0, self.z0 + h * rng.random(n), np.where(w == 1, self.z0, self.z1))
        return np.column_stack([rr * np.cos(th), rr * np.sin(th), z])

    def _inside_local(self, x: np.ndarray) -> np.ndarray:
        return (
            (x[:, 0] ** 2 + x[:, 1] ** 2 < self.radius**2)
            & (x[:, 2] > self.z0)
            & (x[:, 2] < self.z1)
        )


@dataclass
class Prism(Solid):
    """A convex polygon (counter-clockwise, local xy) extruded from ``z0`` to ``z1``."""

    polygon: np.ndarray = field(default_factory=lambda: np.array([[1, 0], [0, 1], [-1, 0.0]]))
    z0: float = -1.0
    z1: float = 1.0

    def _tri(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.polygon
        a, b, c = p[0], p[1:-1], p[2:]
        areas = 0.5 * np.abs(
            (b[:, 0] - a[0]) * (c[:, 1] - a[1]) - (b[:, 1] - a[1]) * (c[:, 0] - a[0])
        )
        return areas, np.stack([np.broadcast_to(a, b.shape), b, c], axis=1)

    def area(self) -> float:
        p = self.polygon
        per = float(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum())
        return 2 * float(self._tri()[0].sum()) + per * (self.z1 - self.z0)

    def _sample_local(self, n: int, rng: np.random.Generator) -> np.ndarray:
        p = self.polygon
        edges = np.roll(p, -1, axis=0) - p
        lens = np.linalg.norm(edges, axis=1)
        h = self.z1 - self.z0
        tri_a, tris = self._tri()
        parts = np.concatenate([lens * h, tri_a, tri_a])
        k = rng.choice(parts.size, size=n, p=parts / parts.sum())
        out = np.empty((n, 3))
        side = k < lens.size
        e = k[side]
        s = rng.random(side.sum())
        out[side, :2] = p[e] + s[:, None] * edges[e]
        out[side, 2] = self.z0 + h * rng.random(side.sum())
        cap = ~side
        j = (k[cap] - lens.size) % tri_a.size
        u, v = rng.random(cap.sum()), rng.random(cap.sum())
        flip = u + v > 1
        u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
        T = tris[j]
        out[cap, :2] = T[:, 0] + u[:, None] * (T[:, 1] - T[:, 0]) + v[:, None] * (T[:, 2] - T[:, 0])
        out[cap, 2] = np.where(k[cap] - lens.size < tri_a.size, self.z0, self.z1)
        return out

    def _inside_local(self, x: np.ndarray) -> np.ndarray:
        p = self.polygon
        edges = np.roll(p, -1, axis=0) - p
        rel = x[:, None, :2] - p[None]
        cross = edges[None, :, 0] * rel[:, :, 1] - edges[None, :, 1] * rel[:, :, 0]
        return np.all(cross > 0, axis=1) & (x[:, 2] > self.z0) & (x[:, 2] < self.z1)


@dataclass
class TorusSector(Solid):
    """Tube of radius ``minor`` around the circle of radius ``major`` (local xy), angles
    ``[0, sweep]``; only the tube surface (the ends are meant to be covered)."""

    major: float = 1.0
    minor: float = 0.3
    sweep: float = math.pi / 2

    def area(self) -> float:
        return 4 * math.pi**2 * self.major * self.minor * self.sweep / (2 * math.pi)

    def _sample_local(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return torus_tube(rng, n, major=self.major, minor=self.minor, sweep=self.sweep)

    def _inside_local(self, x: np.ndarray) -> np.ndarray:
        phi = np.arctan2(x[:, 1], x[:, 0])
        rho = np.hypot(x[:, 0], x[:, 1])
        return (
            (phi > 0)
            & (phi < self.sweep)
            & ((rho - self.major) ** 2 + x[:, 2] ** 2 < self.minor**2)
        )


@dataclass
class Union:
    children: list[Node]

    def surface(self, density: float, rng: np.random.Generator) -> np.ndarray:
        out = []
        for i, c in enumerate(self.children):
            s = c.surface(density, rng)
            for j, o in enumerate(self.children):
                if j != i and s.size:
                    s = s[~o.inside(s)]
            out.append(s)
        return np.concatenate(out)

    def inside(self, x: np.ndarray) -> np.ndarray:
        m = np.zeros(x.shape[0], dtype=bool)
        for c in self.children:
            m |= c.inside(x)
        return m


@dataclass
class Difference:
    a: Node
    b: Node

    def surface(self, density: float, rng: np.random.Generator) -> np.ndarray:
        sa = self.a.surface(density, rng)
        sb = self.b.surface(density, rng)
        return np.concatenate([sa[~self.b.inside(sa)], sb[self.a.inside(sb)]])

    def inside(self, x: np.ndarray) -> np.ndarray:
        return self.a.inside(x) & ~self.b.inside(x)


Node = Solid | Union | Difference


def _cyl(
    radius: float, z0: float, z1: float, *, axis=(0.0, 0.0, 1.0), at=(0.0, 0.0, 0.0)
) -> Cylinder:
    return Cylinder(
        R=_rot_to(np.asarray(axis)), t=np.asarray(at, dtype=np.float64), radius=radius, z0=z0, z1=z1
    )


def _box(half, at=(0.0, 0.0, 0.0)) -> Box:
    return Box(t=np.asarray(at, dtype=np.float64), half=np.asarray(half, dtype=np.float64))


def l_bracket(j: Callable[[float], float]) -> Node:
    L, W, T, H = j(2.0), j(1.0), j(0.25), j(1.4)
    base = _box((L / 2, W / 2, T / 2))
    wall = _box((T / 2, W / 2, H / 2), at=(-L / 2 + T / 2, 0, H / 2 - T / 2 + 0.01))
    hole = _cyl(j(0.2), -1, 1, at=(L / 5, 0, 0))
    return Difference(Union([base, wall]), hole)


def flange(j: Callable[[float], float]) -> Node:
    R, T, rh, H, rb = j(1.2), j(0.25), j(0.55), j(0.7), j(0.3)
    disk = _cyl(R, 0, T)
    hub = _cyl(rh, T - 0.01, H)
    holes: list[Node] = [_cyl(rb, -1, 2)]
    pitch, rs = j(0.88), j(0.12)
    for k in range(6):
        a = 2 * math.pi * k / 6
        holes.append(_cyl(rs, -1, 2, at=(pitch * math.cos(a), pitch * math.sin(a), 0)))
    return Difference(Union([disk, hub]), Union(holes))


def stepped_shaft(j: Callable[[float], float]) -> Node:
    r1, r2, r3 = j(0.45), j(0.33), j(0.22)
    l1, l2, l3 = j(0.8), j(0.9), j(0.7)
    return Union(
        [_cyl(r1, 0, l1), _cyl(r2, l1 - 0.01, l1 + l2), _cyl(r3, l1 + l2 - 0.01, l1 + l2 + l3)]
    )


def hex_nut(j: Callable[[float], float]) -> Node:
    R, H, rb = j(1.0), j(0.8), j(0.5)
    poly = np.array([[R * math.cos(a), R * math.sin(a)] for a in np.arange(6) * math.pi / 3])
    return Difference(Prism(polygon=poly, z0=0, z1=H), _cyl(rb, -1, 2))


def slotted_plate(j: Callable[[float], float]) -> Node:
    L, W, T = j(2.2), j(1.2), j(0.2)
    plate = _box((L / 2, W / 2, T / 2))
    s_len, s_r = j(0.8), j(0.15)
    slot = Union(
        [
            _box((s_len / 2, s_r, 1.0), at=(-0.3, 0, 0)),
            _cyl(s_r, -1, 1, at=(-0.3 - s_len / 2, 0, 0)),
            _cyl(s_r, -1, 1, at=(-0.3 + s_len / 2, 0, 0)),
        ]
    )
    hole = _cyl(j(0.18), -1, 1, at=(0.75, 0, 0))
    return Difference(plate, Union([slot, hole]))


def pipe_elbow(j: Callable[[float], float]) -> Node:
    R, ro, ri, Ls = j(1.0), j(0.38), j(0.22), j(0.6)
    out = Union(
        [
            TorusSector(major=R, minor=ro),
            _cyl(ro, -Ls, 0.01, axis=(0, 1, 0), at=(R, 0, 0)),  # along -y from (R,0,0)
            _cyl(ro, -Ls, 0.01, axis=(1, 0, 0), at=(0, R, 0)),
        ]
    )  # along -x from (0,R,0)
    inner = Union(
        [
            TorusSector(major=R, minor=ri, sweep=math.pi / 2),
            _cyl(ri, -Ls - 0.1, 0.02, axis=(0, 1, 0), at=(R, 0, 0)),
            _cyl(ri, -Ls - 0.1, 0.02, axis=(1, 0, 0), at=(0, R, 0)),
        ]
    )
    return Difference(out, inner)


def gear(j: Callable[[float], float]) -> Node:
    R, T, rb = j(1.0), j(0.3), j(0.3)
    n_teeth = 14
    tooth_h, tooth_w = j(0.18), 2 * math.pi * R / n_teeth * 0.45
    parts: list[Node] = [_cyl(R, 0, T)]
    for k in range(n_teeth):
        a = 2 * math.pi * k / n_teeth
        c, s = math.cos(a), math.sin(a)
        Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        r_mid = R + tooth_h / 2 - 0.02
        parts.append(
            Box(
                R=Rz,
                t=np.array([r_mid * c, r_mid * s, T / 2]),
                half=np.array([tooth_h / 2 + 0.02, tooth_w / 2, T / 2]),
            )
        )
    return Difference(Union(parts), _cyl(rb, -1, 2))


def box_union(j: Callable[[float], float]) -> Node:
    B, s = j(2.0), j(1.0)
    big = _box((B / 2, B / 2, B / 2))
    small = _box((s / 2, s / 2, s / 2), at=(j(0.2), -j(0.1), B / 2 + s / 2 - 0.01))
    side = _box((j(0.35), j(0.6), j(0.3)), at=(B / 2 + j(0.35) - 0.01, 0, -B / 4))
    return Union([big, small, side])


BUILDERS: dict[str, Callable[[Callable[[float], float]], Node]] = {
    "l_bracket": l_bracket,
    "flange": flange,
    "stepped_shaft": stepped_shaft,
    "hex_nut": hex_nut,
    "slotted_plate": slotted_plate,
    "pipe_elbow": pipe_elbow,
    "gear": gear,
    "box_union": box_union,
}


def part(family: str, instance: int = 0, *, jitter: float = 0.08) -> Node:
    """An instance of a family: every dimension scaled by ``U(1 - jitter, 1 + jitter)``.

    ``instance`` seeds the dimensions (0 and jitter 0 give the nominal part).
    """
    rng = np.random.default_rng([FAMILIES.index(family), instance])

    def j(x: float) -> float:
        return x * float(rng.uniform(1 - jitter, 1 + jitter))

    return BUILDERS[family](j)


def sample_part(
    node: Node,
    n: int,
    *,
    seed: int = 0,
    noise: float = 0.0,
    density_ratio: float = 1.0,
    pose: bool = True,
) -> np.ndarray:
    """``n`` surface points of a part, uniform by area unless ``density_ratio > 1``.

    Parameters
    ----------
    node : the CSG tree
    n : int
    seed : int
    noise : float
        Gaussian noise sigma as a fraction of the bounding-box diagonal.
    density_ratio : float
        Density varies linearly by this factor along a random direction.
    pose : bool
        Apply a random rotation and translation.

    Returns
    -------
    ndarray of shape (n, 3)
    """
    rng = np.random.default_rng(seed)
    pts = node.surface(1.0, np.random.default_rng([seed, 1]))
    area_guess = max(pts.shape[0], 1)
    density = 3.0 * n * density_ratio / area_guess
    pts = node.surface(density, np.random.default_rng([seed, 2]))
    if density_ratio > 1:
        d = rng.standard_normal(3)
        s = pts @ (d / np.linalg.norm(d))
        s = (s - s.min()) / max(float(np.ptp(s)), 1e-12)
        keep = rng.random(pts.shape[0]) < (1 + (density_ratio - 1) * s) / density_ratio
        pts = pts[keep]
    pts = pts[rng.permutation(pts.shape[0])[:n]]
    diag = float(np.linalg.norm(np.ptp(pts, axis=0)))
    if noise > 0:
        pts = pts + rng.normal(0.0, noise * diag, pts.shape)
    if pose:
        pts = pts @ random_rotation(rng).T + rng.uniform(-5, 5, 3)
    return pts
