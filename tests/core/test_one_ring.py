"""One-ring maxima on the symmetrised kNN graph."""

from __future__ import annotations

import numpy as np

from hks import one_ring_maxima


def test_one_ring_maxima_on_a_path():
    values = np.array([0.0, 2.0, 1.0, 3.0, 3.0, 0.5])
    # each point's neighbours on a path graph (k=2, ends padded with the one neighbour)
    nb = np.array([[1, 1], [0, 2], [1, 3], [2, 4], [3, 5], [4, 4]])
    # 3.0 at index 3 and 4 tie: the lower index wins; 2.0 at 1 is a local max
    assert one_ring_maxima(values, nb).tolist() == [3, 1]


def test_directed_knn_is_symmetrised():
    # point 2 lists only point 3 as neighbour, point 1 lists 2: without
    # symmetrisation both 1 (value 5) and 2 (value 4) would be maxima
    values = np.array([0.0, 5.0, 4.0, 1.0])
    nb = np.array([[3], [2], [3], [0]])
    assert one_ring_maxima(values, nb).tolist() == [1]


def test_constant_field_on_a_ring_has_one_maximum():
    n = 50
    nb = np.stack([(np.arange(n) - 1) % n, (np.arange(n) + 1) % n], axis=1)
    assert one_ring_maxima(np.ones(n), nb).tolist() == [0]


def test_all_scales_matches_per_scale(rng):
    from hks.neighbors import local_frames
    from hks.one_ring import one_ring_maxima_all_scales
    from synthetic import shapes

    pts = shapes.sphere(2000, seed=3)
    nb = local_frames(pts, 12).neighbors
    sig = rng.random((2000, 7))
    sig[:, 3] = np.round(sig[:, 3], 1)  # many ties
    index, offsets = one_ring_maxima_all_scales(sig, nb)
    assert offsets.shape == (8,)
    for j in range(7):
        assert (
            index[offsets[j] : offsets[j + 1]].tolist() == one_ring_maxima(sig[:, j], nb).tolist()
        )
