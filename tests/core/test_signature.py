"""HKS against the sphere's analytic signature and invariances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hks import (
    AnalysisParams,
    HKSError,
    analyze_points,
    default_times,
    heat_kernel_signature,
    scale_invariant_signature,
)
from synthetic import scans, shapes
from synthetic.shapes import SPHERE_EIGENVALUES


def test_default_times_span(sphere_analysis):
    res = sphere_analysis(20000)
    t = default_times(res.eigenvalues, 100)
    lam = res.eigenvalues[res.eigenvalues > 0]
    assert t.shape == (100,)
    assert t[0] == pytest.approx(4 * math.log(10) / lam.max())
    assert t[-1] == pytest.approx(4 * math.log(10) / lam.min())
    assert np.all(np.diff(np.log(t)) == pytest.approx(np.log(t[1] / t[0])))


@pytest.mark.parametrize(
    "n", [20000, pytest.param(100000, marks=pytest.mark.slow)], ids=["20k", "100k"]
)
def test_sphere_hks_is_constant_and_analytic(sphere_analysis, n):
    res = sphere_analysis(n)
    H, t = res.signature, res.times
    mean = H.mean(axis=0)
    # spread across points, as the coefficient of variation, at every default time
    cv = H.std(axis=0) / mean
    assert cv.max() < 0.01, f"max CV {cv.max():.4f}"
    if n >= 100000:
        # the stricter 1st-99th percentile range: at 20k points it is 1.2 % at the
        # smallest time (sampling noise of the operator), at 100k well inside 1 %
        p1, p99 = np.percentile(H, [1, 99], axis=0)
        assert ((p99 - p1) / mean).max() < 0.01
    k = res.eigenvalues.size
    lam = SPHERE_EIGENVALUES[:k]
    analytic = np.exp(-np.outer(lam, t)).sum(axis=0) / (4 * np.pi)
    assert np.abs(mean / analytic - 1).max() < 0.02


def test_rigid_motion_and_permutation_invariance():
    pts = shapes.cube(3000, seed=11, noise=0.005)
    params = AnalysisParams(n_eigenpairs=40)
    base = analyze_points(pts, params)
    R = scans.random_rotation(3)
    perm = np.random.default_rng(4).permutation(pts.shape[0])
    moved = pts[perm] @ R.T + np.array([100.0, -50.0, 3.0])
    other = analyze_points(moved, params)
    # undo the permutation: cleaned point i of `other` is input point perm[input_index]
    src = perm[other.cloud.input_index]
    order = np.argsort(src)
    assert np.array_equal(src[order], base.cloud.input_index)
    np.testing.assert_allclose(other.eigenvalues, base.eigenvalues, rtol=1e-6, atol=1e-9)
    rel = np.abs(other.signature[order] - base.signature) / np.abs(base.signature)
    assert rel.max() < 1e-6


def test_same_input_is_bit_identical():
    pts = shapes.cube(2500, seed=12, noise=0.01)
    a = analyze_points(pts, AnalysisParams(n_eigenpairs=30))
    b = analyze_points(pts.copy(), AnalysisParams(n_eigenpairs=30))
    assert np.array_equal(a.eigenvalues, b.eigenvalues)
    assert np.array_equal(a.eigenvectors, b.eigenvectors)
    assert np.array_equal(a.signature, b.signature)


def test_heat_trace_normalisation(sphere_analysis):
    res = sphere_analysis(20000)
    from hks.spectrum import Spectrum, SpectrumDiagnostics

    spec = Spectrum(
        res.eigenvalues,
        res.eigenvectors,
        res.mass,
        SpectrumDiagnostics(0.0, 1, float(res.mass.sum()), "x", 0.0, 0.0),
    )
    Hn = heat_kernel_signature(spec, res.times, normalize="heat_trace")
    # the mass-weighted mean of a heat-trace-normalised HKS is 1 / area
    np.testing.assert_allclose((Hn * res.mass[:, None]).sum(axis=0), 1.0, rtol=1e-8)
    with pytest.raises(HKSError):
        heat_kernel_signature(spec, np.array([-1.0]))


def test_scale_invariant_signature_is_scale_invariant():
    pts = shapes.cube(2500, seed=13)
    a = analyze_points(pts, AnalysisParams(n_eigenpairs=40))
    b = analyze_points(pts * 10.0, AnalysisParams(n_eigenpairs=40))
    from hks.spectrum import Spectrum, SpectrumDiagnostics

    def spec(r):
        return Spectrum(
            r.eigenvalues,
            r.eigenvectors,
            r.mass,
            SpectrumDiagnostics(0.0, 1, float(r.mass.sum()), "x", 0.0, 0.0),
        )

    sa, sb = scale_invariant_signature(spec(a)), scale_invariant_signature(spec(b))
    hks_a = a.signature
    rel_si = np.linalg.norm(sa - sb) / np.linalg.norm(sa)
    # the plain HKS at the same absolute times differs wildly between the scales
    hb = heat_kernel_signature(spec(b), a.times)
    rel_plain = np.linalg.norm(hks_a - hb) / np.linalg.norm(hks_a)
    assert rel_si < 0.05
    assert rel_plain > 0.5
