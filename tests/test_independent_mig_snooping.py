"""Independent check of robust MIG's data snooping (:func:`gtsam_mig.estimation.robust.geoposition_robust`).

Everything the package computes is recomputed here in plain numpy from Settergren & Merickel
(2017) and Baarda's data snooping, on the linearized testbed models g_i = x0_i + B_i (X - X0_i)
+ A_i p (the model is linear in its own UTM frame, so Gauss-Newton there converges in one step):

* W_i = (C_m,i + A_i C_p,i A_i')^-1 (eq 5, 7), C_g = (sum B_i' W_i B_i)^-1 (eq 6);
* residual covariance in the fit Q_v,i = W_i^-1 - B_i C_g B_i', withheld W_i^-1 + B_i C_g B_i';
* T_i = v_i' Q_v,i^-1 v_i ~ chi-square(2), redundancy r_i = tr(W_i Q_v,i);
* iterative removal of the worst failing image (largest T_i with p < alpha) and refit.

Only the sensors' attribute names are taken from the package; the package solves in local ENU
and reports in the input frame, so the comparison is in UTM at mm level.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from gtsam_mig.estimation.robust import geoposition_robust
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.io import datasets

ALPHA = 0.001


def _arrays(observations):
    x = np.array([o.measurement for o in observations])
    x0 = np.array([o.sensor.image_point for o in observations])
    X0 = np.array([o.sensor.ground_point for o in observations])
    B = np.array([o.sensor.ground_partials for o in observations])
    A = np.array([o.sensor.sensor_partials for o in observations])
    Cp = np.array([o.sensor.parameter_covariance for o in observations])
    Cm = np.array([o.measurement_covariance for o in observations])
    W = np.linalg.inv(Cm + A @ Cp @ np.transpose(A, (0, 2, 1)))
    return x, x0, X0, B, W


def _mig(x, x0, X0, B, W, mask, iterations=3):
    """Gauss-Newton on X with the images in `mask`; residuals and statistics for all images."""
    X = X0[mask].mean(axis=0)
    Bt = np.transpose(B, (0, 2, 1))
    for _ in range(iterations):  # linear model: the first step lands, the others check it
        v = x - (x0 + np.einsum("nij,nj->ni", B, X - X0))
        N = np.einsum("nij,njk,nkl->il", Bt[mask], W[mask], B[mask])
        b = np.einsum("nij,njk,nk->i", Bt[mask], W[mask], v[mask])
        X = X + np.linalg.solve(N, b)
    v = x - (x0 + np.einsum("nij,nj->ni", B, X - X0))
    Cg = np.linalg.inv(N)
    explained = B @ Cg @ Bt
    sign = np.where(mask, -1.0, 1.0)[:, None, None]
    Q = np.linalg.inv(W) + sign * explained
    T = np.einsum("ni,nij,nj->n", v, np.linalg.inv(Q), v)
    r = np.einsum("nij,nji->n", W, Q)
    return X, Cg, T, stats.chi2.sf(T, 2), r, v


def _snoop(x, x0, X0, B, W, alpha=ALPHA):
    mask = np.ones(len(x), dtype=bool)
    rejected = []
    while True:
        X, Cg, T, p, r, v = _mig(x, x0, X0, B, W, mask)
        failing = mask & (p < alpha)
        if not failing.any() or 2 * mask.sum() - 3 <= 2:
            return X, Cg, T, p, r, mask, rejected
        worst = int(np.argmax(np.where(failing, T, -np.inf)))
        rejected.append(worst)
        mask[worst] = False


@pytest.fixture(scope="module")
def clean(testbed):
    return testbed.observations(datasets.balanced_subset(20))


def _blundered(clean):
    """Images 3 and 12 moved by 30 px and 80 px in fixed directions."""
    out = list(clean)
    for i, size, angle in ((3, 30.0, 0.7), (12, 80.0, 2.1)):
        o = out[i]
        out[i] = ImageObservation(o.sensor, o.measurement + size * np.array([np.cos(angle), np.sin(angle)]),
                                  o.measurement_covariance, o.image_id)
    return out


def _compare(observations, loss):
    mine = _snoop(*_arrays(observations))
    X, Cg, T, p, r, mask, rejected = mine
    theirs = geoposition_robust(observations, loss=loss, alpha=ALPHA)
    s = theirs.report.statistics
    np.testing.assert_allclose(theirs.result.point, X, rtol=0, atol=1e-3)
    np.testing.assert_allclose(theirs.result.covariance, Cg, rtol=0, atol=1e-6 * np.abs(Cg).max())
    np.testing.assert_array_equal(theirs.inlier, mask)
    assert theirs.report.rejected_indices == rejected
    np.testing.assert_allclose(s.statistic, T, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(s.p_value, p, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(s.redundancy, r, rtol=1e-6)
    np.testing.assert_array_equal(s.dof, 2)
    return mine, theirs


@pytest.mark.parametrize("loss", [None, "cauchy"])
def test_clean_subset_matches_numpy_mig(clean, loss):
    (X, Cg, T, p, r, mask, rejected), theirs = _compare(clean, loss)
    assert rejected == [] and mask.all()
    # first principles: the redundancy numbers of a fit sum to 2n - 3
    assert r.sum() == pytest.approx(2 * len(clean) - 3, rel=1e-9)


@pytest.mark.parametrize("loss", [None, "cauchy"])
def test_two_blunders_rejected_like_numpy_snooping(clean, loss):
    bad = _blundered(clean)
    (X, Cg, T, p, r, mask, rejected), theirs = _compare(bad, loss)
    assert sorted(rejected) == [3, 12]
    # withheld images: redundancy above 2, the inliers' sum to 2n' - 3
    assert np.all(r[~mask] > 2.0)
    assert r[mask].sum() == pytest.approx(2 * mask.sum() - 3, rel=1e-9)
    assert theirs.rejected_image_ids == [clean[i].image_id for i in rejected]
    # the inlier fit equals the clean fit without images 3 and 12
    keep = np.ones(len(clean), bool)
    keep[[3, 12]] = False
    X_clean = _mig(*_arrays(clean), keep)[0]
    np.testing.assert_allclose(X, X_clean, atol=1e-9)
