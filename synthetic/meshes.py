"""Triangle-mesh parts for inspection: polycubes as exact meshes (the asymmetric
``bracket``: one right registration), uniform samples of a mesh with their face
normals, and a defect, a smooth bump raised on a sample."""

from __future__ import annotations

import numpy as np

from hks.inspection import orient_faces


def polycube_mesh(occupancy: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """The boundary of a union of voxels (``occupancy[i, j, k]`` true = voxel
    ``[i, i+1] x [j, j+1] x [k, k+1] * step``) as triangles, oriented outwards."""
    occ = np.pad(np.asarray(occupancy, dtype=bool), 1)
    quads = []
    for axis in range(3):
        diff = np.diff(occ.astype(np.int8), axis=axis)
        o = np.argwhere(diff != 0)
        o[:, axis] += 1
        j, k = (axis + 1) % 3, (axis + 2) % 3
        ej = np.zeros(3, dtype=np.int64)
        ek = np.zeros(3, dtype=np.int64)
        ej[j], ek[k] = 1, 1
        quads.append(np.stack([o, o + ej, o + ej + ek, o + ek], axis=1))
    q = np.concatenate(quads)
    uniq, inv = np.unique(q.reshape(-1, 3), axis=0, return_inverse=True)
    inv = inv.ravel().reshape(-1, 4)
    faces = np.concatenate([inv[:, [0, 1, 2]], inv[:, [0, 2, 3]]])
    verts = (uniq - 1).astype(np.float64) * step
    return verts, orient_faces(verts, faces)


def bracket(subdivide: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A plate with a tower at one corner and a rib on one side: no symmetry,
    so a registration has one right answer.  About 3 x 2 x 1.5 units; each
    0.5 voxel split ``subdivide`` times per axis (the same surface, finer
    triangles and more vertices)."""
    occ = np.zeros((6, 4, 3), dtype=bool)
    occ[:, :, 0] = True
    occ[:2, :2, 1:] = True
    occ[4:, 3, 1] = True
    k = int(subdivide)
    fine = occ.repeat(k, axis=0).repeat(k, axis=1).repeat(k, axis=2)
    return polycube_mesh(fine, 0.5 / k)


def sample_mesh(
    vertices: np.ndarray, faces: np.ndarray, n: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform by area on the mesh, and the (outward) normal of each."""
    rng = np.random.default_rng(seed)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    f = rng.choice(faces.shape[0], n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    over = u + v > 1
    u[over], v[over] = 1 - u[over], 1 - v[over]
    pts = a[f] + u[:, None] * (b - a)[f] + v[:, None] * (c - a)[f]
    return pts, (cross / area[:, None])[f]


def add_bump(
    points: np.ndarray, normals: np.ndarray, centre: np.ndarray, radius: float, height: float
) -> np.ndarray:
    """Raise the points within ``radius`` of ``centre`` whose normal is the centre's
    face's (the nearest point's) by ``height (1 - (r / radius)^2)^2`` along it."""
    r = np.linalg.norm(points - centre, axis=1)
    face = normals[np.argmin(r)]
    on = (r < radius) & (normals @ face > 0.99)
    lift = np.where(on, height * np.clip(1 - (r / radius) ** 2, 0, 1) ** 2, 0.0)
    return points + lift[:, None] * normals
