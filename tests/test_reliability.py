"""Baarda reliability (gtsam_mig.estimation.reliability) against a numpy reference and by simulation.

The reference is written here from the definitions, not from the module: the non-centrality of a
bias nabla in block i is nabla' C^-1 Q_v C^-1 nabla with Q_v = C - J C_x J' computed from the
dense normal equations; the MDB is found by sweeping the bias direction round the circle, and
the shift of the point by the Gauss-Newton step C_x J' C^-1 nabla of the biased data.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.estimation.reliability import block_reliability, mig_reliability, noncentrality, point_reliability
from gtsam_mig.estimation.snooping import block_statistics
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.plumbing.errors import InputError

ALPHA = 0.001


def test_noncentrality_matches_the_normal_closed_form_for_one_dof():
    # one dof: T = (z + delta)^2; power = P(|z + delta| > c) ~ Phi(delta - c) (the far tail is ~1e-13)
    c, zb = stats.norm.isf(ALPHA / 2), stats.norm.ppf(0.80)
    assert noncentrality(ALPHA, 0.80, 1) == pytest.approx((c + zb) ** 2, rel=1e-9)
    lam2 = noncentrality(ALPHA, 0.80, 2)
    assert stats.ncx2.sf(stats.chi2.isf(ALPHA, 2), 2, lam2) == pytest.approx(0.80, abs=1e-10)
    assert lam2 > (c + zb) ** 2  # a 2-dof test needs a larger bias for the same power
    with pytest.raises(InputError, match="power"):
        noncentrality(0.05, 0.01, 2)


def _dense_fit(b, w_inv):
    """C_x and, per block, Q_v and the gain G = C_x J' from the stacked normal equations."""
    w = np.linalg.inv(w_inv)
    n = np.einsum("kji,kjl,klm->im", b, w, b)
    cx = np.linalg.inv(n)
    q = w_inv - b @ cx @ np.transpose(b, (0, 2, 1))
    gain = cx @ np.transpose(b, (0, 2, 1))
    return cx, q, gain


def _swept(c, q, gain, lam0):
    """Largest MDB (px) and largest point shift (m) over bias directions, by sweeping the angle."""
    theta = np.linspace(0.0, np.pi, 200001)
    d = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    ci = np.linalg.inv(c)
    lam_unit = np.einsum("ti,ij,jk,kl,tl->t", d, ci, q, ci, d)
    size = np.sqrt(lam0 / lam_unit)
    shifts = (gain @ ci @ (d * size[:, None]).T).T
    return size.max(), np.linalg.norm(shifts, axis=1).max(), np.abs(shifts[:, 2]).max()


def test_block_reliability_equals_the_swept_reference():
    rng = np.random.default_rng(5)
    n = 5
    b = rng.normal(size=(n, 2, 3)) * [[1.0, 0.8, 0.3]]
    a = rng.normal(size=(n, 2, 2))
    w_inv = a @ np.transpose(a, (0, 2, 1)) + 0.3 * np.eye(2)
    _cx, q, gain = _dense_fit(b, w_inv)
    rel = block_reliability(w_inv, b @ gain, gain, ALPHA, 0.80)
    lam0 = noncentrality(ALPHA, 0.80, 2)
    assert np.all(rel.testable_directions == 2)
    np.testing.assert_allclose(rel.redundancy.sum(), 2 * n - 3, rtol=1e-10)
    for i in range(n):
        mdb, shift, vertical = _swept(w_inv[i], q[i], gain[i], lam0)
        assert rel.mdb[i] == pytest.approx(mdb, rel=1e-6)
        assert rel.shift_norm[i] == pytest.approx(shift, rel=1e-6)
        assert rel.shift_vertical[i] == pytest.approx(vertical, rel=1e-6)
        assert np.linalg.norm(rel.shift[i]) == pytest.approx(shift, rel=1e-9)


def test_two_views_leave_one_untestable_direction_each():
    rng = np.random.default_rng(6)
    b = rng.normal(size=(2, 2, 3))
    w_inv = np.tile(np.eye(2), (2, 1, 1))
    _cx, q, gain = _dense_fit(b, w_inv)
    rel = block_reliability(w_inv, b @ gain, gain)
    assert np.all(rel.testable_directions == 1) and np.all(rel.untestable)
    assert np.all(np.isinf(rel.mdb))
    # the untestable direction of each image moves the point without a residual
    for i in range(2):
        r, u = np.linalg.eigh(q[i])
        null = u[:, 0]
        assert r[0] == pytest.approx(0.0, abs=1e-12)
        assert rel.untestable_shift_per_sigma[i] == pytest.approx(np.linalg.norm(gain[i] @ null), rel=1e-8)
    (point,) = point_reliability(rel, [0, 0], 1)
    assert point.untestable and np.isinf(point.max_shift)


def test_a_blunder_at_the_mdb_is_found_with_the_stated_power(testbed):
    """Monte Carlo on a real MIG fit of 4 testbed images: a bias of MDB size in the worst
    direction of image 1 is detected by the package's own snooping statistic in 80% +- 2 points
    of 20,000 draws, and moves the point by the predicted shift on average."""
    observations = ObservationSet(testbed.observations([0, 250, 500, 750]))
    result = geoposition(observations)
    rel, point = mig_reliability(observations, result)
    assert not point.untestable and np.isfinite(point.max_shift)
    lin = observations.linearize(result.frame, np.zeros(3))
    b, w_inv = lin.ground_partials, lin.image_covariance
    cx, q, gain = _dense_fit(b, w_inv)
    np.testing.assert_allclose(result.covariance_enu, cx, rtol=1e-6)
    i = 1
    ci = np.linalg.inv(w_inv[i])
    mu, directions = np.linalg.eigh(ci @ q[i] @ ci)  # the weakest pixel direction first
    bias = directions[:, 0] * np.sqrt(noncentrality(ALPHA, 0.80, 2) / mu[0])
    assert np.linalg.norm(bias) == pytest.approx(rel.mdb[i], rel=1e-6)
    rng = np.random.default_rng(7)
    trials = 20000
    lower = np.linalg.cholesky(w_inv)
    e = np.einsum("kij,tkj->tki", lower, rng.normal(size=(trials, len(b), 2)))
    e[:, i] += bias
    w = np.linalg.inv(w_inv)
    dx = np.einsum("ij,kmj,kml,tkl->ti", cx, b, w, e)  # the fit's step from the truth
    v = e - np.einsum("kij,tj->tki", b, dx)
    explained = np.repeat((b[i] @ cx @ b[i].T)[None], trials, 0)
    stat = block_statistics(v[:, i], np.repeat(w_inv[i][None], trials, 0), explained)
    detected = np.mean(stat.p_value < ALPHA)
    assert detected == pytest.approx(0.80, abs=0.02)
    predicted = gain[i] @ np.linalg.solve(w_inv[i], bias)
    assert np.all(np.abs(dx.mean(axis=0) - predicted) < 5 * np.sqrt(np.diag(cx) / trials))
    assert np.linalg.norm(predicted) <= rel.shift_norm[i] * (1 + 1e-9)
