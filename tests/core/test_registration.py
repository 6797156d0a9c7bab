"""The trimmed point-to-plane ICP of hks.registration run on many poses at once:
each pose gets the numbers it gets alone, and the model's KD-tree and normals are
kept per sample."""

from __future__ import annotations

import numpy as np

from hks.registration import _icp, _icp_batch, _model_surface, _rodrigues
from synthetic import csg


def _surface() -> np.ndarray:
    return csg.sample_part(csg.part("l_bracket", 0), 1500, seed=4, pose=False)


def test_icp_of_many_poses_gives_each_pose_its_own_numbers():
    dst = _surface()
    src = _surface()[:128] + 0.001
    tree, normals = _model_surface(dst)
    rng = np.random.default_rng(0)
    R = np.stack([_rodrigues(rng.normal(scale=0.15, size=(1, 3)))[0] for _ in range(7)])
    t = rng.normal(scale=0.05 * float(np.ptp(dst)), size=(7, 3))
    gate = 0.1 * float(np.linalg.norm(np.ptp(dst, axis=0)))
    Rb, tb, err = _icp_batch(src, dst, tree, normals, R, t, gate, 7)
    for i in range(7):  # a pose that stops early keeps its numbers too
        Ri, ti, ei = _icp(src, dst, tree, normals, R[i], t[i], gate, 7)
        assert np.array_equal(Ri, Rb[i]) and np.array_equal(ti, tb[i])
        assert np.array_equal(ei, err[i])
    # and the steps did something: the mean error fell from the starts'
    _, _, before = _icp_batch(src, dst, tree, normals, R, t, gate, 0)
    assert float(np.mean(err**2)) < float(np.mean(before**2))


def test_the_model_surface_is_kept_per_sample():
    dst = _surface()
    a = _model_surface(dst)
    assert _model_surface(dst.copy()) is a  # the same bytes: kept
    assert not a[1].flags.writeable
    b = _model_surface(dst[::-1].copy())
    assert b is not a
