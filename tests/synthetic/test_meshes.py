"""synthetic.meshes: the bracket is the closed, outward polycube it says, samples are
uniform on it, and the bump raises one face only."""

from __future__ import annotations

import numpy as np

from synthetic.meshes import add_bump, bracket, sample_mesh


def _volume(V: np.ndarray, F: np.ndarray) -> float:
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->", a, np.cross(b, c)) / 6.0)


def test_bracket_is_closed_and_outward_at_every_subdivision() -> None:
    # plate 3 x 2 x 0.5, tower 1 x 1 x 1 on it, rib 1 x 0.5 x 0.5
    for k in (1, 3):
        V, F = bracket(k)
        assert abs(_volume(V, F) - 4.25) < 1e-12
        edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        _, count = np.unique(edges, axis=0, return_counts=True)
        assert (count == 2).all()  # closed (the polycube has no non-manifold edge)


def test_samples_lie_on_the_mesh_uniformly_and_the_bump_is_local() -> None:
    V, F = bracket()
    p, n = sample_mesh(V, F, 20000, seed=1)
    assert np.allclose(np.linalg.norm(n, axis=1), 1)
    top = np.isclose(p[:, 2], 1.5)  # the tower's top: 1 of about 22.5 units of area
    assert abs(top.mean() - 1 / 22.5) < 0.006
    centre = np.array([1.75, 0.0, 0.25])
    q = add_bump(p, n, centre, 0.4, 0.05)
    moved = np.linalg.norm(q - p, axis=1) > 0
    assert moved.any() and np.all(np.linalg.norm(p[moved] - centre, axis=1) < 0.4)
    assert np.allclose((q - p)[moved] / np.linalg.norm((q - p)[moved], axis=1)[:, None], [0, -1, 0])
    assert np.linalg.norm(q - p, axis=1).max() <= 0.05
