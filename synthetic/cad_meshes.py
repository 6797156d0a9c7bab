"""CAD-like parts with exact triangle meshes, for measuring accuracy.

Every generator returns a :class:`Mesh` (vertices, triangles) built by robust
CSG (manifold3d): the mesh *is* the part, flat-faceted, watertight and
consistently oriented, so a fine FEM on it is the reference the point-cloud
Laplacian is compared with (``bench/accuracy.py``).  The families cover what
engineering parts have and what the point-cloud operator finds hard:

* thin plates and washers (walls down to a couple of sample spacings),
* blocks with through-holes and a pocket, a ribbed plate,
* boxes whose edges are rounded with fillets of several radii,
* thin shells: an open-top tray and a closed hollow box,
* a sheet-metal bracket (bent sheet with holes),

and families kept out of the operator's tuning, to judge it on parts it has
not seen (docs/accuracy.md, "Parts not tuned on"):

* a pipe (walls of a few spacings, both faces curved),
* a thick plate with a through slot and an edge notch,
* a U channel of sheet with bends of two radii and holes,
* a stepped shaft (revolved) with chamfers and a groove,
* a flange: disk, hub, bore and countersunk bolt holes,
* a spur-gear-like disk (teeth) with a keyed bore.

Sizes are in arbitrary units; :func:`scaled_to_unit_area` makes the area 1,
and :func:`wall_for_spacings` picks a wall thickness that is a given number
of sample spacings once the part is scaled to unit area and sampled with N
points (spacing ``sqrt(1/N)``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh: ``vertices`` (nv, 3) float64, ``faces`` (nf, 3) int64."""

    vertices: np.ndarray
    faces: np.ndarray

    @property
    def triangle_areas(self) -> np.ndarray:
        v = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    @property
    def area(self) -> float:
        return float(self.triangle_areas.sum())


def _manifold() -> Any:
    try:
        import manifold3d
    except ImportError as exc:  # pragma: no cover - dev extra
        raise ImportError(
            "synthetic.cad_meshes needs manifold3d (pip install 'manifold3d')"
        ) from exc
    return manifold3d


def _to_mesh(solid: Any) -> Mesh:
    m = solid.to_mesh64() if hasattr(solid, "to_mesh64") else solid.to_mesh()
    v = np.asarray(m.vert_properties, dtype=np.float64)[:, :3]
    f = np.asarray(m.tri_verts, dtype=np.int64)
    if f.size == 0:
        raise ValueError("the CSG produced an empty solid")
    return Mesh(np.ascontiguousarray(v), np.ascontiguousarray(f))


def _box(sx: float, sy: float, sz: float, at: tuple[float, float, float] = (0, 0, 0)) -> Any:
    mf = _manifold()
    return mf.Manifold.cube((sx, sy, sz), center=True).translate(at)


def _cyl(r: float, h: float, at: tuple[float, float, float] = (0, 0, 0), seg: int = 64) -> Any:
    mf = _manifold()
    return mf.Manifold.cylinder(h, r, r, seg, center=True).translate(at)


def plate_with_holes(thickness: float = 0.05) -> Mesh:
    """A 1 x 0.6 plate with three through-holes of different radii."""
    s = _box(1.0, 0.6, thickness)
    for x, r in ((-0.3, 0.08), (0.05, 0.12), (0.33, 0.05)):
        s = s - _cyl(r, 2 * thickness + 0.1, (x, 0.0, 0.0))
    return _to_mesh(s)


def washer(thickness: float = 0.05, outer: float = 0.5, inner: float = 0.25) -> Mesh:
    """A flat ring: the thin-wall case where both faces share one tangent plane."""
    s = _cyl(outer, thickness, seg=96) - _cyl(inner, thickness + 0.1, seg=64)
    return _to_mesh(s)


def block_with_holes_and_pocket() -> Mesh:
    """A 1 x 0.7 x 0.4 block, two through-holes, a rectangular pocket 0.2 deep."""
    s = _box(1.0, 0.7, 0.4)
    s = s - _cyl(0.07, 0.6, (-0.32, 0.18, 0.0))
    s = s - _cyl(0.07, 0.6, (-0.32, -0.18, 0.0))
    s = s - _box(0.4, 0.4, 0.3, (0.2, 0.0, 0.2))
    return _to_mesh(s)


def ribbed_plate(rib: float = 0.04) -> Mesh:
    """A base plate with three parallel ribs of width ``rib`` and a cross rib."""
    s = _box(1.0, 0.6, 0.06, (0, 0, -0.03))
    for y in (-0.2, 0.0, 0.2):
        s = s + _box(0.9, rib, 0.15, (0.0, y, 0.075))
    s = s + _box(rib, 0.5, 0.15, (0.3, 0.0, 0.075))
    return _to_mesh(s)


def filleted_box(radius: float, size: tuple[float, float, float] = (1.0, 0.6, 0.4)) -> Mesh:
    """A box whose 12 edges are rounded with ``radius`` (hull of 8 corner spheres).

    The hull is qhull's (scipy), not manifold3d's ``batch_hull``: on the
    finely tessellated spheres of r = 0.18 (116 segments) that one folded the
    surface over itself near an edge (5 inverted faces, and 2.1 % more area
    than the convex surface it stands for), which the bench then counted as
    a 2.2 % area defect of the operator (docs/accuracy.md, "Areas").
    """
    from scipy.spatial import ConvexHull

    mf = _manifold()
    hx, hy, hz = (0.5 * s - radius for s in size)
    seg = max(24, math.ceil(2 * math.pi * radius / 0.01 / 4) * 4)
    ball = _to_mesh(mf.Manifold.sphere(radius, seg)).vertices
    corners = np.concatenate(
        [
            ball + np.array([sx * hx, sy * hy, sz * hz])
            for sx in (-1, 1)
            for sy in (-1, 1)
            for sz in (-1, 1)
        ]
    )
    hull = ConvexHull(corners)
    used, faces = np.unique(hull.simplices, return_inverse=True)
    faces = faces.reshape(-1, 3).astype(np.int64)
    v = corners[used]
    # qhull's simplices are not oriented: turn each outwards (the hull is convex)
    t = v[faces]
    normal = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    inward = np.einsum("ij,ij->i", normal, t.mean(axis=1) - v.mean(axis=0)) < 0
    faces[inward] = faces[inward][:, ::-1]
    return Mesh(np.ascontiguousarray(v), np.ascontiguousarray(faces))


def tray(wall: float = 0.03) -> Mesh:
    """An open-top tray 1 x 0.7 x 0.3 with walls and floor of thickness ``wall``."""
    outer = _box(1.0, 0.7, 0.3)
    inner = _box(1.0 - 2 * wall, 0.7 - 2 * wall, 0.3, (0.0, 0.0, wall))
    return _to_mesh(outer - inner)


def hollow_box(wall: float = 0.04) -> Mesh:
    """A closed box 1 x 0.7 x 0.5 with a cavity: two shells, two components."""
    outer = _box(1.0, 0.7, 0.5)
    inner = _box(1.0 - 2 * wall, 0.7 - 2 * wall, 0.5 - 2 * wall)
    return _to_mesh(outer - inner)


def sheet_bracket(sheet: float = 0.03, bend_radius: float = 0.05) -> Mesh:
    """An L bracket bent from a sheet: two flanges, a rounded bend, two holes."""
    mf = _manifold()
    width = 0.5
    ri, ro = bend_radius, bend_radius + sheet
    # profile in the x-z plane: horizontal flange, quarter-annulus bend, vertical flange
    arc = [(ro * math.cos(a), ro * math.sin(a)) for a in np.linspace(-math.pi / 2, 0, 16)]
    arc_in = [(ri * math.cos(a), ri * math.sin(a)) for a in np.linspace(0, -math.pi / 2, 16)]
    flange = 0.6
    profile = [
        (-flange, -ro),
        *arc[1:-1],
        (ro, 0.0),
        (ro, flange),
        (ri, flange),
        (ri, 0.0),
        *arc_in[1:-1],
        (-flange, -ri),
    ]
    cs = mf.CrossSection([profile])
    solid = cs.extrude(width).translate((0, 0, -width / 2)).rotate((90, 0, 0))
    # profile (x, z) in the extrusion's (x, y): after rotating about x by 90 the
    # extrusion axis is -y and the profile's second axis is z
    for x in (-0.35, -0.15):
        solid = solid - _cyl(0.05, 0.4, (x, 0.0, -ri - sheet / 2))
    hole = (
        _cyl(0.05, 0.4, (0.0, 0.0, 0.0)).rotate((0, 90, 0)).translate((ri + sheet / 2, 0.0, 0.35))
    )
    solid = solid - hole
    return _to_mesh(solid)


def pipe(wall: float = 0.03, outer: float = 0.15, length: float = 1.0) -> Mesh:
    """A straight tube: outer radius ``outer``, wall ``wall``, open ends (annuli)."""
    s = _cyl(outer, length, seg=96) - _cyl(outer - wall, length + 0.1, seg=96)
    return _to_mesh(s)


def slotted_plate(thickness: float = 0.03) -> Mesh:
    """A 1 x 0.6 plate with a rounded through slot, a round hole and a notch in one edge."""
    mf = _manifold()
    s = _box(1.0, 0.6, thickness)
    slot = mf.Manifold.hull(
        _cyl(0.06, 2 * thickness + 0.1, (-0.3, 0.05, 0.0))
        + _cyl(0.06, 2 * thickness + 0.1, (0.1, 0.05, 0.0))
    )
    s = s - slot
    s = s - _cyl(0.07, 2 * thickness + 0.1, (0.32, -0.1, 0.0))
    s = s - _box(0.16, 0.2, 2 * thickness + 0.1, (-0.05, -0.3, 0.0))  # notch from the -y edge
    return _to_mesh(s)


def _bend(
    centre: tuple[float, float], r: float, a0: float, a1: float, n: int = 16
) -> list[tuple[float, float]]:
    """An arc in the profile plane from angle ``a0`` to ``a1`` (degrees), ends excluded."""
    cx, cz = centre
    ang = np.radians(np.linspace(a0, a1, n))[1:-1]
    return [(cx + r * math.cos(a), cz + r * math.sin(a)) for a in ang]


def channel(sheet: float = 0.03, radii: tuple[float, float] = (0.03, 0.09)) -> Mesh:
    """A U channel bent from a sheet: web, two flanges, bends of two inner radii, holes.

    Profile in the x-z plane (web at the bottom, flanges up), extruded 0.6
    along y; two holes through the web and one through each flange.
    """
    mf = _manifold()
    a, height, width = 0.35, 0.3, 0.6
    (r1, r2), t = radii, sheet
    o1, o2 = r1 + t, r2 + t  # outer radii
    c1, c2 = (-a + o1, o1), (a - o2, o2)  # bend centres
    profile = [
        (-a, height),
        (-a, o1),
        *_bend(c1, o1, 180, 270),
        (-a + o1, 0.0),
        (a - o2, 0.0),
        *_bend(c2, o2, 270, 360),
        (a, o2),
        (a, height),
        (a - t, height),
        (a - t, o2),
        *_bend(c2, r2, 360, 270),
        (a - o2, t),
        (-a + o1, t),
        *_bend(c1, r1, 270, 180),
        (-a + t, o1),
        (-a + t, height),
    ]
    solid = mf.CrossSection([profile]).extrude(width).translate((0, 0, -width / 2))
    solid = solid.rotate((90, 0, 0))  # profile (x, z), extruded along y
    for y in (-0.15, 0.15):
        solid = solid - _cyl(0.05, 0.2, (0.0, y, 0.0))
    for x in (-a + t / 2, a - t / 2):
        solid = solid - _cyl(0.04, 0.2, (0.0, 0.0, 0.0)).rotate((0, 90, 0)).translate(
            (x, 0.1, 0.19)
        )
    return _to_mesh(solid)


def stepped_shaft(seg: int = 96) -> Mesh:
    """A shaft of three diameters revolved about z, chamfered ends, a groove in the middle step."""
    mf = _manifold()
    # (radius, axial position), counter-clockwise in the half plane radius >= 0
    profile = [
        (0.0, 0.0),
        (0.10, 0.0),
        (0.12, 0.02),  # chamfer
        (0.12, 0.30),
        (0.09, 0.30),  # shoulder
        (0.09, 0.50),
        (0.072, 0.50),  # groove
        (0.072, 0.53),
        (0.09, 0.53),
        (0.09, 0.70),
        (0.06, 0.70),  # shoulder
        (0.06, 0.985),
        (0.045, 1.0),  # chamfer
        (0.0, 1.0),
    ]
    return _to_mesh(mf.CrossSection([profile]).revolve(seg))


def flange(plate: float = 0.06) -> Mesh:
    """A round flange: disk of thickness ``plate``, a hub, a bore and six countersunk bolt holes."""
    mf = _manifold()
    s = _cyl(0.5, plate, seg=128) + _cyl(0.18, 0.2, (0.0, 0.0, plate / 2 + 0.1 - 0.01), seg=96)
    s = s - _cyl(0.1, 1.0, seg=96)
    sink = 0.025  # countersink depth; 45 degrees from the hole's radius 0.035
    for k in range(6):
        ang = 2 * math.pi * k / 6
        at = (0.36 * math.cos(ang), 0.36 * math.sin(ang), 0.0)
        s = s - _cyl(0.035, plate + 0.1, at, seg=48)
        cone = mf.Manifold.cylinder(sink + 0.01, 0.035, 0.035 + sink + 0.01, 48)
        s = s - cone.translate((at[0], at[1], plate / 2 - sink))
    return _to_mesh(s)


def gear(teeth: int = 24, thickness: float = 0.1) -> Mesh:
    """A spur-gear-like disk: trapezoidal teeth on a root circle, a bore with a keyway."""
    mf = _manifold()
    root, tip = 0.4, 0.47
    outline = []
    for k in range(teeth):
        a = 2 * math.pi * k / teeth
        pitch = 2 * math.pi / teeth
        # root arc, flank up, tip land, flank down (angles as fractions of the pitch)
        for frac, r in ((0.0, root), (0.2, root), (0.35, tip), (0.65, tip), (0.8, root)):
            outline.append((r * math.cos(a + frac * pitch), r * math.sin(a + frac * pitch)))
    disk = mf.CrossSection([outline]).extrude(thickness).translate((0, 0, -thickness / 2))
    bore = _cyl(0.1, thickness + 0.1, seg=64) + _box(0.05, 0.06, thickness + 0.1, (0.0, 0.11, 0.0))
    return _to_mesh(disk - bore)


def scaled_to_unit_area(mesh: Mesh) -> tuple[Mesh, float]:
    """The mesh scaled (about its area centroid) to area 1, and the factor used."""
    a = mesh.triangle_areas
    centroid = (mesh.vertices[mesh.faces].mean(axis=1) * a[:, None]).sum(axis=0) / a.sum()
    s = 1.0 / math.sqrt(float(a.sum()))
    return Mesh((mesh.vertices - centroid) * s, mesh.faces), s


def wall_for_spacings(build: Callable[[float], Mesh], spacings: float, n_points: int) -> float:
    """The thickness argument of ``build`` giving walls of ``spacings`` sample spacings.

    After scaling to unit area and sampling ``n_points`` points the spacing is
    ``n_points**-0.5``; the area depends on the thickness, hence a few fixed-point steps.
    """
    target = spacings / math.sqrt(n_points)
    h = target
    for _ in range(6):
        scale = 1.0 / math.sqrt(build(h).area)
        h = target / scale
    return h


def midpoint_subdivide(mesh: Mesh) -> Mesh:
    """Split every triangle into four at its edge midpoints (keeps flat faces exactly)."""
    v, f = mesh.vertices, mesh.faces
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e.sort(axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    mids = 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])
    m = v.shape[0] + inv.reshape(3, -1).T  # midpoint index of edges 01, 12, 20
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
    faces = np.concatenate(
        [
            np.stack([a, m01, m20], axis=1),
            np.stack([m01, b, m12], axis=1),
            np.stack([m20, m12, c], axis=1),
            np.stack([m01, m12, m20], axis=1),
        ]
    )
    return Mesh(np.concatenate([v, mids]), faces)


def sample_on_mesh(mesh: Mesh, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform by area on the triangles, and each point's unit face normal."""
    rng = np.random.default_rng(seed)
    a = mesh.triangle_areas
    tri = rng.choice(a.size, size=n, p=a / a.sum())
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    v = mesh.vertices[mesh.faces[tri]]
    pts = (
        (1 - r1)[:, None] * v[:, 0]
        + (r1 * (1 - r2))[:, None] * v[:, 1]
        + (r1 * r2)[:, None] * v[:, 2]
    )
    nrm = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    return pts, nrm


def read_binary_stl(path: str) -> Mesh:
    """A binary STL file as a welded mesh (vertices merged where bit-identical)."""
    raw = np.fromfile(path, dtype=np.uint8)
    n = int(raw[80:84].view("<u4")[0])
    rec = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    if raw.size < 84 + n * rec.itemsize:
        raise ValueError(f"{path}: not a binary STL (truncated)")
    tris = raw[84 : 84 + n * rec.itemsize].view(rec)["v"].astype(np.float64).reshape(-1, 3)
    verts, inv = np.unique(tris, axis=0, return_inverse=True)
    faces = inv.reshape(-1, 3).astype(np.int64)
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return Mesh(verts, faces[ok])


def wall_thickness(mesh: Mesh, n_samples: int = 20_000, seed: int = 1) -> float:
    """Thinnest wall of a closed part: the 2 % quantile of inward distances to the opposite face.

    From points on the mesh, the nearest other sample lying along the face
    normal (within 25 degrees) whose face is parallel (|n.n'| > 0.9) is on the
    other side of the wall.  Normals need not be oriented.
    """
    from scipy.spatial import cKDTree

    pts, nrm = sample_on_mesh(mesh, n_samples, seed)
    tree = cKDTree(pts)
    spacing = math.sqrt(mesh.area / n_samples)
    d, j = tree.query(pts, k=200, workers=-1)
    diff = pts[j] - pts[:, None, :]
    along = np.abs(np.einsum("nkj,nj->nk", diff, nrm))
    par = np.abs(np.einsum("nkj,nj->nk", nrm[j], nrm))
    hit = (along > 0.9 * d) & (par > 0.9) & (d > 0.5 * spacing)
    dd = np.where(hit, d, np.inf).min(axis=1)
    finite = dd[np.isfinite(dd)]
    if finite.size < 0.01 * n_samples:
        return math.inf
    return float(np.quantile(finite, 0.02))


def refine_to_length(mesh: Mesh, length: float, max_faces: int = 1_500_000) -> Mesh:
    """The same flat-faceted surface with edges of about ``length`` at most.

    Watertight meshes go through manifold3d's conforming edge splitting; others
    (soups, non-manifold CAD exports) get midpoint 1-to-4 subdivision until the
    longest edge is below ``length``.  Both keep every vertex on the original
    triangles, so the geometry is unchanged.  Subdivision stops before
    ``max_faces`` triangles.
    """
    try:
        mf = _manifold()
        solid = mf.Manifold(mf.Mesh(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32)))
        if solid.status().name == "NoError" and not solid.is_empty():
            out = _to_mesh(solid.refine_to_length(length))
            if abs(out.area - mesh.area) <= 1e-5 * mesh.area:
                return out
    except (ImportError, RuntimeError, ValueError):
        pass
    out = mesh
    while True:
        v = out.vertices[out.faces]
        longest = max(
            float(np.linalg.norm(v[:, i] - v[:, (i + 1) % 3], axis=1).max()) for i in range(3)
        )
        if longest <= length or 4 * out.faces.shape[0] > max_faces:
            return out  # the bench prints the two levels' difference either way
        out = midpoint_subdivide(out)


def fem_eigenvalues(mesh: Mesh, k: int = 30) -> np.ndarray:
    """The ``k`` smallest non-zero eigenvalues of the mesh's intrinsic-Delaunay cotan FEM.

    ``robust_laplacian.mesh_laplacian`` (lumped mass) and shift-invert Lanczos
    with a CHOLMOD factor; the shift sits just below zero relative to the first
    eigenvalues (``-1e-3`` for a unit-area part), not relative to the largest
    diagonal, which slivers make huge.  One zero eigenvalue per component is dropped.
    """
    import robust_laplacian
    import scipy.sparse.linalg as sla
    from sksparse.cholmod import cholesky

    L, M = robust_laplacian.mesh_laplacian(
        np.ascontiguousarray(mesh.vertices), np.ascontiguousarray(mesh.faces)
    )
    L, M = L.tocsc(), M.tocsc()
    sigma = -1e-3 / mesh.area
    factor = cholesky((L - sigma * M).tocsc())
    n = L.shape[0]
    op = sla.LinearOperator((n, n), matvec=factor, dtype=np.float64)
    v0 = np.random.default_rng(0).standard_normal(n)
    kk = k + 8  # room for one zero per component
    vals = np.sort(sla.eigsh(L, k=kk, M=M, sigma=sigma, OPinv=op, which="LM", v0=v0)[0])
    nz = vals[vals > 1e-6 * vals[-1]]
    if nz.size < k:
        raise ValueError(f"only {nz.size} non-zero eigenvalues among the {kk} computed")
    return nz[:k]
